"""Reports of evaluations and comparisons: Markdown (Table B1 / B2 style) and CSV."""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Iterable, Mapping, Sequence

from core.calibration.validation.comparison import Comparison
from core.calibration.validation.evaluation import Evaluation
from core.calibration.validation.metrics import MATCHED_15, ROM_UNRELIABLE_DEG, ChannelMetrics, Summary


def _f(x: float, digits: int = 2) -> str:
    return "-" if math.isnan(x) else f"{x:.{digits}f}"


def _r(m: ChannelMetrics) -> str:
    return _f(m.r, 3) + ("†" if m.r_unreliable and not math.isnan(m.r) else "")


def _ordered(ev: Evaluation, metrics: Mapping[str, ChannelMetrics]) -> tuple[list[str], list[str],
                                                                             list[str]]:
    """(matched in MATCHED_15 order, other clinical, informational) channel names scored."""
    roles = {c.name: c.role for c in ev.channels}
    matched = [n for n in MATCHED_15 if n in metrics]
    clinical = [c.name for c in ev.channels if c.role == "clinical" and c.name in metrics
                and c.name not in MATCHED_15]
    info = [n for n in metrics if roles.get(n) != "clinical" and n not in MATCHED_15]
    return matched, clinical, info


def to_markdown(evaluation: Evaluation, *, title: str) -> str:
    """A Table B1 / B2 style report: per-channel metrics, summary rows, bootstrap interval,
    per-activity table, folds, settings and (when measured) time taken."""
    ev = evaluation
    lines = [f"# {title}", ""]
    what = ("Leave-one-subject-out: each subject scored with a table fitted on the others only"
            if ev.mode == "loso" else f"Fixed table `{ev.label}` scored on every trial (no fitting)")
    lines += [what + ".", "",
              f"- subjects: {len(ev.subjects)} ({', '.join(ev.subjects)}); trials: {len(ev.scores)}; "
              f"folds: {len(ev.folds) if ev.mode == 'loso' else '-'}"]
    lines += [f"- {k}: {v}" for k, v in ev.settings.items()]
    if ev.timings:
        lines.append("- time taken: " + ", ".join(f"{k} {v:.1f} s" for k, v in ev.timings.items()))
    else:
        lines.append("- time taken: not measured")
    b = ev.bootstrap
    if b is not None:
        lines += ["", f"**Matched {len(ev.matched.channels)}-DOF MAE {_f(b.mae_matched.value)}° "
                  f"(95% CI {_f(b.mae_matched.low)}–{_f(b.mae_matched.high)}°)**, cMAE "
                  f"{_f(b.cmae_matched.value)}° ({_f(b.cmae_matched.low)}–{_f(b.cmae_matched.high)}°); "
                  f"all clinical ({len(ev.clinical.channels)}) MAE {_f(b.mae_clinical.value)}° "
                  f"({_f(b.mae_clinical.low)}–{_f(b.mae_clinical.high)}°). Subject bootstrap, "
                  f"{b.draws} draws, seed {b.seed}."]
    lines += ["", "## Per channel", "",
              "| Channel | n trials | MAE (°) | cMAE (°) | RMSE (°) | r | r per trial | bias (°) "
              "| ROM (°) | MAE 95% CI (°) |",
              "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    matched, clinical, info = _ordered(ev, ev.metrics)

    def row(n: str) -> str:
        m = ev.metrics[n]
        ci = "-" if b is None or n not in b.channels else (
            f"{_f(b.channels[n].low)}–{_f(b.channels[n].high)}")
        return (f"| {n} | {m.n_trials} | {_f(m.mae)} | {_f(m.cmae)} | {_f(m.rmse)} | {_r(m)} | "
                f"{_f(m.r_trial_mean, 3)} | {_f(m.bias)} | {_f(m.rom_median, 1)} | {ci} |")

    def mean_row(label: str, s: Summary) -> str:
        return (f"| **{label}** | | **{_f(s.mae)}** | **{_f(s.cmae)}** | **{_f(s.rmse)}** | "
                f"**{_f(s.r, 3)}** | | | | |")

    lines += [row(n) for n in matched]
    if matched:
        lines.append(mean_row(f"{len(matched)}-DOF mean (OpenCap-matched)", ev.matched))
    lines += [row(n) for n in clinical]
    if ev.clinical.channels:
        lines.append(mean_row(f"{len(ev.clinical.channels)}-DOF mean (all clinical)", ev.clinical))
    lines += [row(n) for n in info]
    lines += ["", "MAE, cMAE (each trial's bias removed) and RMSE pool all frames of all trials; r is "
              "Pearson over the pooled frames, 'r per trial' the mean of per-trial r. "
              f"† marks a channel whose median per-trial reference range (ROM) is below "
              f"{ROM_UNRELIABLE_DEG:g}°: its r is unreliable, its MAE is not."]
    if ev.by_activity:
        acts = list(ev.by_activity)
        counts = {a: len({s.trial_id for s in ev.scores if (s.activity or "(none)") == a}) for a in acts}
        lines += ["", "## Per activity (r / RMSE° / MAE°)", "",
                  "| Channel | " + " | ".join(f"{a} (n={counts[a]})" for a in acts) + " |",
                  "|---|" + "---|" * len(acts)]
        for n in [*matched, *clinical, *info]:
            cells = []
            for a in acts:
                m = ev.by_activity[a].get(n)
                cells.append("-" if m is None else f"{_r(m)} / {_f(m.rmse, 1)} / {_f(m.mae, 1)}")
            lines.append(f"| {n} | " + " | ".join(cells) + " |")
        for k, label in ((0, "matched mean"), (1, "clinical mean")):
            cells = [f"{_f(ev.activity_summaries[a][k].r)} / {_f(ev.activity_summaries[a][k].rmse, 1)} / "
                     f"{_f(ev.activity_summaries[a][k].mae, 1)}" for a in acts]
            lines.append(f"| **{label}** | " + " | ".join(cells) + " |")
    if ev.folds:
        lines += ["", "## Folds", "", "| held-out subject | training subjects | train trials | "
                  "scored trials | table | fit (s) |", "|---|---|---:|---:|---|---:|"]
        for f in ev.folds:
            lines.append(f"| {f.subject} | {', '.join(f.train_subjects)} | {len(f.train_trials)} | "
                         f"{len(f.test_trials)} | {f.table_id} | "
                         f"{'-' if f.fit_s is None else f'{f.fit_s:.1f}'} |")
    return "\n".join(lines) + "\n"


_CSV_FIELDS = ("scope", "channel", "role", "matched15", "n_trials", "n_frames", "mae_deg", "cmae_deg",
               "rmse_deg", "bias_deg", "r", "r_trial_mean", "rom_median_deg", "r_unreliable",
               "mae_trial_sd_deg", "mae_ci95_low_deg", "mae_ci95_high_deg")


def _csv(rows: Iterable[Sequence[object]]) -> str:
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerows(rows)
    return buf.getvalue()


def _cell(x: object, digits: int = 4) -> object:
    """CSV cell: empty for None/NaN, ``true``/``false``, floats with ``digits`` decimals."""
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return ""
    if isinstance(x, bool):
        return str(x).lower()
    return f"{x:.{digits}f}" if isinstance(x, float) else x


def to_csv(evaluation: Evaluation, *, by_activity: bool = False) -> str:
    """One row per channel (``scope`` = ``all``), or per activity and channel, then the summary
    rows ``mean_matched`` and ``mean_clinical`` of each scope. Degrees; empty = undefined."""
    ev = evaluation
    roles = {c.name: c.role for c in ev.channels}
    scopes: dict[str, tuple[Mapping[str, ChannelMetrics], tuple[Summary, Summary]]] = (
        {a: (ev.by_activity[a], ev.activity_summaries[a]) for a in ev.by_activity} if by_activity
        else {"all": (ev.metrics, (ev.matched, ev.clinical))})
    rows: list[Sequence[object]] = [_CSV_FIELDS]
    for scope, (metrics, (sm, sc)) in scopes.items():
        matched, clinical, info = _ordered(ev, metrics)
        for n in [*matched, *clinical, *info]:
            m = metrics[n]
            ci = ev.bootstrap.channels.get(n) if ev.bootstrap is not None and scope == "all" else None
            rows.append([_cell(v) for v in (
                scope, n, roles.get(n, ""), n in MATCHED_15, m.n_trials, m.n_frames, m.mae, m.cmae,
                m.rmse, m.bias, m.r, m.r_trial_mean, m.rom_median, m.r_unreliable, m.mae_trial_sd,
                None if ci is None else ci.low, None if ci is None else ci.high)])
        for label, s in (("mean_matched", sm), ("mean_clinical", sc)):
            ci = None
            if ev.bootstrap is not None and scope == "all":
                ci = ev.bootstrap.mae_matched if label == "mean_matched" else ev.bootstrap.mae_clinical
            rows.append([_cell(v) for v in (
                scope, label, "summary", None, len(s.channels), None, s.mae, s.cmae, s.rmse, None, s.r,
                None, None, None, None, None if ci is None else ci.low, None if ci is None else ci.high)])
    return _csv(rows)


def trials_csv(evaluation: Evaluation) -> str:
    """One row per trial and channel: subject, activity, shift (s), n, MAE, cMAE, bias, r, ROM."""
    rows: list[Sequence[object]] = [("trial", "subject", "activity", "camera", "table", "shift_s",
                                     "channel", "n", "mae_deg", "cmae_deg", "bias_deg", "r", "rom_deg")]
    for s in evaluation.scores:
        for name, cs in s.channels.items():
            rows.append([_cell(v) for v in (s.trial_id, s.subject, s.activity, s.camera, s.table_id,
                                            s.shift_s, name, cs.n, cs.mae, cs.sum_abs_centred / cs.n,
                                            cs.bias, cs.r, cs.range_ref)])
    return _csv(rows)


def comparison_markdown(comparison: Comparison) -> str:
    """The paired comparison as Markdown: the matched-mean difference with its interval and a
    per-channel table."""
    c = comparison
    spans = c.diff.low <= 0 <= c.diff.high
    verdict = ("the interval spans zero: not distinguishable on these subjects" if spans else
               (f"`{c.label_b}` is less accurate" if c.diff.value > 0 else f"`{c.label_b}` is more accurate"))
    lines = [f"# `{c.label_b}` against `{c.label_a}`", "",
             f"Paired by subject ({len(c.subjects)} subjects, {c.n_trials} trials), subject bootstrap "
             f"with {c.draws} draws (seed {c.seed}); matched mean over {len(c.matched_channels)} channels.",
             "",
             f"**Matched MAE: {_f(c.mae_a)}° → {_f(c.mae_b)}°, difference {c.diff.value:+.2f}° "
             f"(95% CI {c.diff.low:+.2f}° to {c.diff.high:+.2f}°)**: {verdict}; share of draws with "
             f"the second worse: {_f(c.share_b_worse)}.",
             "", "| Channel | MAE A (°) | MAE B (°) | B - A (°) | 95% CI (°) |", "|---|---:|---:|---:|---:|"]
    for ch in c.channels:
        lines.append(f"| {ch.name} | {_f(ch.mae_a)} | {_f(ch.mae_b)} | {ch.diff.value:+.2f} | "
                     f"{ch.diff.low:+.2f} to {ch.diff.high:+.2f} |")
    return "\n".join(lines) + "\n"


def comparison_csv(comparison: Comparison) -> str:
    """One row per channel both scored, then ``mean_matched``: MAE of each side and ``b - a``
    with its paired 95 % interval (degrees)."""
    c = comparison
    rows: list[Sequence[object]] = [("channel", "matched15", "mae_a_deg", "mae_b_deg", "diff_deg",
                                     "diff_ci95_low_deg", "diff_ci95_high_deg")]
    for ch in c.channels:
        rows.append([_cell(v) for v in (ch.name, ch.name in MATCHED_15, ch.mae_a, ch.mae_b,
                                        ch.diff.value, ch.diff.low, ch.diff.high)])
    rows.append([_cell(v) for v in ("mean_matched", None, c.mae_a, c.mae_b, c.diff.value, c.diff.low,
                                    c.diff.high)])
    return _csv(rows)
