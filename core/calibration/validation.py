"""Held-out accuracy of calibration tables: scoring, pooled metrics, subject bootstrap, reports.

The validation protocol of the paper (section 2.4, Appendix B): every trial is scored against
a table that never saw its subject (leave-one-subject-out, ``evaluate_loso``), or against one
fixed table (``evaluate_table``, e.g. a shipped one). Pure computation: no files, no clock
(pass ``clock=time.perf_counter`` to get phase timings), deterministic for a given seed.

Scoring one trial (``score_trial``): the table's angles from ``extract_batch`` (the deployed
filter, Butterworth 6 Hz, unless ``filter`` says otherwise), the reference resampled at the
recording's times shifted by the trial's alignment (``core.calibration.fitting.align_trial``; 0 when
alignment is off), and per channel present in both the errors ``e = prediction - reference``
(degrees) over the frames where both are finite.

Pooled metrics per channel (Table B1), over all frames of all scored trials:

- ``MAE = sum|e| / N``; ``cMAE`` the same after removing each trial's mean error (its bias);
  ``RMSE = sqrt(sum e^2 / N)``; ``N`` the frame count, so longer trials weigh more;
- ``r``: Pearson correlation of prediction and reference over the concatenated frames of all
  trials (between-trial offsets count), combined exactly from per-trial moments;
  ``r_trial_mean`` is the plain mean of the per-trial correlations, for comparison;
- ``r_unreliable`` (Table B1's dagger): the *median per-trial* reference range of motion
  (max - min within a trial) is below 15 degrees. Per trial, not pooled: pooling would count
  offsets between subjects as motion and let one wide trial hide many flat ones.

Summary rows: the OpenCap-matched mean is the plain mean of per-channel MAE / cMAE / RMSE / r
over the ``MATCHED_15`` channels present; the clinical mean does the same over every scored
channel whose role is clinical (the paper's 25-DOF row for SOMA). Intervals come from a
bootstrap over subjects (resampled with replacement), vectorised as a matrix product of draw
multiplicities with per-subject sums.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Literal, Protocol

import numpy as np
from numpy.typing import NDArray

from core.calibration.fitting import FitSettings, align_trial, fit_table
from core.calibration.trials import Trial, reference_at
from core.extractor import extract_batch
from core.filters import FilterSpec
from core.tables import Channel, Skeleton, Table

__all__ = [
    "MATCHED_15",
    "ROM_UNRELIABLE_DEG",
    "Bootstrap",
    "ChannelComparison",
    "ChannelMetrics",
    "ChannelScore",
    "Comparison",
    "Evaluation",
    "Fitter",
    "Fold",
    "Interval",
    "Summary",
    "TrialScore",
    "compare",
    "comparison_csv",
    "comparison_markdown",
    "evaluate_loso",
    "evaluate_table",
    "score_trial",
    "summarise",
    "to_csv",
    "to_markdown",
    "trials_csv",
]

Float = NDArray[np.float64]
Clock = Callable[[], float]

#: Table B1's upper block: the fifteen channels with a direct OpenCap Monocular counterpart.
MATCHED_15 = ("ankle_angle_r", "ankle_angle_l", "knee_angle_r", "knee_angle_l", "hip_flexion_r",
              "hip_flexion_l", "hip_adduction_r", "hip_adduction_l", "hip_rotation_r",
              "hip_rotation_l", "pelvis_tilt", "pelvis_list", "lumbar_extension", "lumbar_bending",
              "lumbar_rotation")
_DEFAULT_FIT = FitSettings()
#: Below this median per-trial reference range of motion (degrees) a correlation is flagged.
ROM_UNRELIABLE_DEG = 15.0


class _Fitted(Protocol):
    @property
    def table(self) -> Table: ...


class Fitter(Protocol):
    """What ``evaluate_loso`` calls per fold; ``core.calibration.fitting.fit_table`` is one."""

    def __call__(self, trials: Sequence[Trial], skeleton: Skeleton, *, template: str,
                 settings: FitSettings, table_id: str) -> _Fitted: ...


# -- per trial -------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True, eq=False)
class ChannelScore:
    """One trial, one channel: ``pred``/``ref [n]`` degrees over the frames where both are
    finite, and the sums the pooled metrics need (``e = pred - ref``)."""

    n: int
    sum_abs: float  # sum |e|
    sum_sq: float  # sum e^2
    bias: float  # mean e
    sum_abs_centred: float  # sum |e - bias|
    mean_pred: float
    mean_ref: float
    ss_pred: float  # sum (pred - mean_pred)^2
    ss_ref: float
    sp: float  # sum (pred - mean_pred)(ref - mean_ref)
    range_ref: float  # max - min of ref
    pred: Float
    ref: Float

    @classmethod
    def from_arrays(cls, pred: Float, ref: Float) -> ChannelScore:
        """Score paired samples (already restricted to frames where both are finite)."""
        e = pred - ref
        bias = float(e.mean())
        dp, dr = pred - pred.mean(), ref - ref.mean()
        return cls(n=len(e), sum_abs=float(np.abs(e).sum()), sum_sq=float(e @ e), bias=bias,
                   sum_abs_centred=float(np.abs(e - bias).sum()), mean_pred=float(pred.mean()),
                   mean_ref=float(ref.mean()), ss_pred=float(dp @ dp), ss_ref=float(dr @ dr),
                   sp=float(dp @ dr), range_ref=float(ref.max() - ref.min()), pred=pred, ref=ref)

    @property
    def errors(self) -> Float:
        """``pred - ref [n]`` degrees."""
        out: Float = self.pred - self.ref
        return out

    @property
    def centred(self) -> Float:
        """Errors with this trial's bias removed ``[n]`` degrees."""
        out: Float = self.errors - self.bias
        return out

    @property
    def mae(self) -> float:
        return self.sum_abs / self.n

    @property
    def r(self) -> float:
        """This trial's Pearson r (NaN when either series is constant)."""
        den = math.sqrt(self.ss_pred * self.ss_ref)
        return self.sp / den if den > 0 else math.nan


@dataclass(frozen=True, slots=True)
class TrialScore:
    """One trial scored with one table; ``channels`` maps channel name to its score."""

    trial_id: str
    subject: str
    activity: str | None
    camera: str | None
    table_id: str
    shift_s: float
    n_frames: int
    n_valid: int  # frames the extractor accepted
    channels: Mapping[str, ChannelScore]


def score_trial(trial: Trial, table: Table, *, filter: FilterSpec | None = None,
                shift_s: float = 0.0) -> TrialScore:
    """Score ``trial`` with ``table``: extraction over its recording, reference at
    ``t + shift_s``; every channel both have with at least one frame where both are finite.

    Raises ``ValueError`` naming the trial when the table cannot read its recording or no
    channel can be scored.
    """
    rec = trial.recording
    try:
        series = extract_batch(table, rec.R, rec.t, segments=rec.segments, root=rec.root,
                               rest=rec.rest, up=rec.up, filter=filter)
    except ValueError as exc:
        raise ValueError(f"trial {trial.spec.id}: {trial.spec.recording.name}: {exc}") from None
    ref = reference_at(trial, rec.t, shift_s=shift_s)
    scores: dict[str, ChannelScore] = {}
    for k, ch in enumerate(series.channels):
        if ch.name not in ref:
            continue
        p, r = series.angles[:, k], np.asarray(ref[ch.name], dtype=np.float64)
        both = np.isfinite(p) & np.isfinite(r)
        if both.any():
            scores[ch.name] = ChannelScore.from_arrays(p[both], r[both])
    spec = trial.spec
    if not scores:
        raise ValueError(f"trial {spec.id}: no channel of table {table.id!r} overlaps its "
                         f"reference in time and name (reference has {sorted(ref)})")
    return TrialScore(trial_id=spec.id, subject=str(spec.subject), activity=spec.activity,
                      camera=None if spec.camera is None else str(spec.camera), table_id=table.id,
                      shift_s=float(shift_s), n_frames=len(rec.t), n_valid=int(series.valid.sum()),
                      channels=scores)


# -- pooled metrics --------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ChannelMetrics:
    """Pooled accuracy of one channel over a set of trials (degrees; see module docstring)."""

    name: str
    n_trials: int
    n_frames: int
    mae: float
    cmae: float
    rmse: float
    bias: float  # frame-weighted mean error
    r: float  # pooled over all frames
    r_trial_mean: float  # mean of per-trial r
    rom_median: float  # median per-trial reference range
    r_unreliable: bool
    mae_trial_sd: float  # SD of the per-trial MAEs (outliers show here)


def _pool(name: str, scores: Sequence[ChannelScore]) -> ChannelMetrics:
    n = np.array([s.n for s in scores], dtype=np.float64)
    N = float(n.sum())
    mp = np.array([s.mean_pred for s in scores])
    mr = np.array([s.mean_ref for s in scores])
    gp, gr = float(n @ mp) / N, float(n @ mr) / N
    spp = sum(s.ss_pred for s in scores) + float(n @ (mp - gp) ** 2)
    srr = sum(s.ss_ref for s in scores) + float(n @ (mr - gr) ** 2)
    spr = sum(s.sp for s in scores) + float(n @ ((mp - gp) * (mr - gr)))
    den = math.sqrt(spp * srr)
    trial_r = [s.r for s in scores if not math.isnan(s.r)]
    rom = float(np.median([s.range_ref for s in scores]))
    maes = np.array([s.mae for s in scores])
    return ChannelMetrics(
        name=name, n_trials=len(scores), n_frames=int(N),
        mae=sum(s.sum_abs for s in scores) / N,
        cmae=sum(s.sum_abs_centred for s in scores) / N,
        rmse=math.sqrt(sum(s.sum_sq for s in scores) / N),
        bias=sum(s.bias * s.n for s in scores) / N,
        r=spr / den if den > 0 else math.nan,
        r_trial_mean=float(np.mean(trial_r)) if trial_r else math.nan,
        rom_median=rom, r_unreliable=rom < ROM_UNRELIABLE_DEG,
        mae_trial_sd=float(maes.std(ddof=1)) if len(maes) > 1 else 0.0,
    )


def _channel_metrics(scores: Iterable[TrialScore], names: Sequence[str]) -> dict[str, ChannelMetrics]:
    per: dict[str, list[ChannelScore]] = {n: [] for n in names}
    for ts in scores:
        for name, cs in ts.channels.items():
            if name in per:
                per[name].append(cs)
    return {n: _pool(n, s) for n, s in per.items() if s}


@dataclass(frozen=True, slots=True)
class Summary:
    """Plain means of per-channel metrics over ``channels`` (a summary row of Table B1)."""

    channels: tuple[str, ...]
    mae: float
    cmae: float
    rmse: float
    r: float  # mean over the channels whose r is defined


def _summary(metrics: Mapping[str, ChannelMetrics], names: Iterable[str]) -> Summary:
    chosen = tuple(n for n in names if n in metrics)
    if not chosen:
        return Summary((), math.nan, math.nan, math.nan, math.nan)
    rs = [metrics[n].r for n in chosen if not math.isnan(metrics[n].r)]
    return Summary(chosen, float(np.mean([metrics[n].mae for n in chosen])),
                   float(np.mean([metrics[n].cmae for n in chosen])),
                   float(np.mean([metrics[n].rmse for n in chosen])),
                   float(np.mean(rs)) if rs else math.nan)


# -- bootstrap -------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Interval:
    """A point estimate and its 95 % percentile bootstrap interval."""

    value: float
    low: float
    high: float


@dataclass(frozen=True, slots=True)
class Bootstrap:
    """Subject-bootstrap intervals: ``draws`` resamples of the subjects with replacement."""

    draws: int
    seed: int
    subjects: tuple[str, ...]
    mae_matched: Interval
    cmae_matched: Interval
    mae_clinical: Interval
    channels: Mapping[str, Interval]  # per-channel MAE


def _natural_key(text: str) -> tuple[int, int | str]:
    return (0, int(text)) if text.isdigit() else (1, text)


def _subject_sums(scores: Sequence[TrialScore], subjects: Sequence[str],
                  names: Sequence[str]) -> tuple[Float, Float, Float]:
    """Per subject and channel: ``sum|e|``, ``sum|e - bias|`` and frame counts ``[S, K]``."""
    si = {s: i for i, s in enumerate(subjects)}
    ki = {n: k for k, n in enumerate(names)}
    A, C, N = (np.zeros((len(subjects), len(names))) for _ in range(3))
    for ts in scores:
        i = si[ts.subject]
        for name, cs in ts.channels.items():
            if name in ki:
                A[i, ki[name]] += cs.sum_abs
                C[i, ki[name]] += cs.sum_abs_centred
                N[i, ki[name]] += cs.n
    return A, C, N


def _multiplicities(n_subjects: int, draws: int, seed: int) -> Float:
    """``[draws, S]`` how often each subject appears in each resample (rows sum to ``S``)."""
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, n_subjects, size=(draws, n_subjects))
    flat = (idx + n_subjects * np.arange(draws)[:, None]).ravel()
    out: Float = np.bincount(flat, minlength=draws * n_subjects).reshape(draws, n_subjects).astype(
        np.float64)
    return out


def _ratio(num: Float, den: Float) -> Float:
    out: Float = np.divide(num, den, out=np.full(num.shape, np.nan), where=den > 0)
    return out


def _mean_over(values: Float, columns: Sequence[int]) -> Float:
    """Row means of ``values[:, columns]`` ignoring NaN (NaN where none is defined), no warning."""
    if not columns:
        return np.full(values.shape[0], np.nan)
    sub = values[:, list(columns)]
    ok = np.isfinite(sub)
    count = ok.sum(axis=1)
    return _ratio(np.where(ok, sub, 0.0).sum(axis=1), count.astype(np.float64))


def _interval(value: float, draws: Float) -> Interval:
    finite = draws[np.isfinite(draws)]
    if not len(finite):
        return Interval(value, math.nan, math.nan)
    low, high = np.percentile(finite, [2.5, 97.5])
    return Interval(value, float(low), float(high))


def _bootstrap(scores: Sequence[TrialScore], names: Sequence[str], matched: Sequence[str],
               clinical: Sequence[str], draws: int, seed: int) -> Bootstrap | None:
    subjects = tuple(sorted({s.subject for s in scores}, key=_natural_key))
    if draws <= 0 or not names:
        return None
    A, C, N = _subject_sums(scores, subjects, names)
    M = _multiplicities(len(subjects), draws, seed)
    mn = M @ N
    mae, cmae = _ratio(M @ A, mn), _ratio(M @ C, mn)
    point_mae, point_cmae = _ratio(A.sum(0), N.sum(0)), _ratio(C.sum(0), N.sum(0))
    col = {n: k for k, n in enumerate(names)}
    mcols = [col[n] for n in matched if n in col]
    ccols = [col[n] for n in clinical if n in col]

    def both(values: Float, point: Float, cols: list[int]) -> Interval:
        return _interval(float(_mean_over(point[None], cols)[0]), _mean_over(values, cols))

    return Bootstrap(
        draws=draws, seed=seed, subjects=subjects,
        mae_matched=both(mae, point_mae, mcols), cmae_matched=both(cmae, point_cmae, mcols),
        mae_clinical=both(mae, point_mae, ccols),
        channels={n: _interval(float(point_mae[k]), mae[:, k]) for n, k in col.items()},
    )


# -- evaluations -----------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Fold:
    """One LOSO fold: the held-out ``subject``, who trained its table, what it scored."""

    subject: str
    train_subjects: tuple[str, ...]
    train_trials: tuple[str, ...]
    test_trials: tuple[str, ...]
    table_id: str
    fit_s: float | None = None


@dataclass(frozen=True, slots=True)
class Evaluation:
    """Scores of every trial and their pooled metrics (build with ``summarise``)."""

    label: str
    mode: Literal["loso", "fixed"]
    scores: tuple[TrialScore, ...]
    channels: tuple[Channel, ...]  # in table order; roles say which are clinical
    folds: tuple[Fold, ...]
    metrics: Mapping[str, ChannelMetrics]
    matched: Summary
    clinical: Summary
    bootstrap: Bootstrap | None
    by_activity: Mapping[str, Mapping[str, ChannelMetrics]]
    activity_summaries: Mapping[str, tuple[Summary, Summary]]  # (matched, clinical)
    settings: Mapping[str, str] = field(default_factory=dict)
    timings: Mapping[str, float] = field(default_factory=dict)

    @property
    def subjects(self) -> tuple[str, ...]:
        return tuple(sorted({s.subject for s in self.scores}, key=_natural_key))

    @property
    def trial_ids(self) -> tuple[str, ...]:
        return tuple(s.trial_id for s in self.scores)

    def heldout_for_channels(self) -> dict[str, dict[str, float | bool]]:
        """Channel name -> ``{mae_deg, cmae_deg, rmse_deg, r, r_unreliable}`` as a table's
        ``heldout`` stores it (rounded; ``r`` left out where undefined)."""
        out: dict[str, dict[str, float | bool]] = {}
        for name, m in self.metrics.items():
            entry: dict[str, float | bool] = {"mae_deg": round(m.mae, 3), "cmae_deg": round(m.cmae, 3),
                                              "rmse_deg": round(m.rmse, 3)}
            if not math.isnan(m.r):
                entry["r"] = round(m.r, 3)
            entry["r_unreliable"] = m.r_unreliable
            out[name] = entry
        return out

    def metrics_for_provenance(self) -> dict[str, Any]:
        """The ``provenance.metrics`` object of a table (keys as in ``soma_gemx.json``):
        ``mae_15dof_deg``, ``cmae_15dof_deg``, ``r_15dof``, ``mae_15dof_ci95_deg`` over the
        matched channels present, ``mae_<n>dof_deg`` etc. over the ``n`` clinical channels
        (``*_clinical*`` when ``n`` is 15), and the counts behind them."""
        def num(x: float) -> float | None:
            return None if math.isnan(x) else round(x, 3)

        m, c = self.matched, self.clinical
        tag = "clinical" if len(c.channels) == 15 else f"{len(c.channels)}dof"
        out: dict[str, Any] = {
            "mae_15dof_deg": num(m.mae), "cmae_15dof_deg": num(m.cmae), "rmse_15dof_deg": num(m.rmse),
            "r_15dof": num(m.r),
        }
        b = self.bootstrap

        def ci(iv: Interval | None) -> list[float] | None:
            if iv is None or math.isnan(iv.low) or math.isnan(iv.high):
                return None
            return [round(iv.low, 3), round(iv.high, 3)]

        out["mae_15dof_ci95_deg"] = ci(None if b is None else b.mae_matched)
        out.update({f"mae_{tag}_deg": num(c.mae), f"cmae_{tag}_deg": num(c.cmae), f"r_{tag}": num(c.r)})
        out[f"mae_{tag}_ci95_deg"] = ci(None if b is None else b.mae_clinical)
        out.update({
            "matched_channels": len(m.channels), "clinical_channels": len(c.channels),
            "subjects": len(self.subjects), "trials": len(self.scores), "folds": len(self.folds),
            "bootstrap_draws": 0 if b is None else b.draws, "bootstrap_seed": None if b is None else b.seed,
        })
        return {k: v for k, v in out.items() if v is not None}

    def validation_text(self) -> str:
        """One sentence for ``provenance.validation``."""
        what = ("Leave-one-subject-out, held-out subject scored" if self.mode == "loso"
                else f"Fixed table {self.label} scored on every trial")
        counts = sorted({m.n_trials for m in self.metrics.values()})
        n = "-".join(str(c) for c in counts[:: max(1, len(counts) - 1)])  # "90" or "60-90"
        return (f"{what}: {len(self.subjects)} subjects ({', '.join(self.subjects)}), "
                f"{len(self.scores)} trials, n = {n} trials per channel; "
                + "; ".join(f"{k} {v}" for k, v in self.settings.items())
                + "; metrics as defined in core/calibration/validation.py (pooled over frames)")


def summarise(
    scores: Sequence[TrialScore], *, channels: Sequence[Channel], label: str,
    mode: Literal["loso", "fixed"], folds: Sequence[Fold] = (), bootstrap: int = 20000,
    seed: int = 0, settings: Mapping[str, str] | None = None,
    timings: Mapping[str, float] | None = None,
) -> Evaluation:
    """Pool ``scores`` into an ``Evaluation`` (metrics, summaries, bootstrap, activities)."""
    names = [c.name for c in channels]
    clinical_names = [c.name for c in channels if c.role == "clinical"]
    metrics = _channel_metrics(scores, names)
    boot = _bootstrap(scores, [n for n in names if n in metrics], MATCHED_15, clinical_names,
                      bootstrap, seed)
    activities: dict[str, list[TrialScore]] = {}
    if any(s.activity is not None for s in scores):
        for s in scores:
            activities.setdefault(s.activity or "(none)", []).append(s)
    by_activity = {a: _channel_metrics(group, names) for a, group in activities.items()}
    return Evaluation(
        label=label, mode=mode, scores=tuple(scores), channels=tuple(channels), folds=tuple(folds),
        metrics=metrics, matched=_summary(metrics, MATCHED_15),
        clinical=_summary(metrics, clinical_names), bootstrap=boot, by_activity=by_activity,
        activity_summaries={a: (_summary(m, MATCHED_15), _summary(m, clinical_names))
                            for a, m in by_activity.items()},
        settings=dict(settings or {}), timings=dict(timings or {}),
    )


def _check_trials(trials: Sequence[Trial]) -> None:
    if not trials:
        raise ValueError("no trials to evaluate")
    ids = [t.spec.id for t in trials]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise ValueError(f"trial id(s) {dup} appear more than once")


def _filter_text(filter: FilterSpec | None) -> str:
    spec = filter or FilterSpec()
    return f"butterworth {spec.cutoff_hz:g} Hz" if spec.kind == "butterworth" else spec.kind


def _tick(clock: Clock | None) -> float:
    return clock() if clock is not None else 0.0


def evaluate_table(
    trials: Sequence[Trial], table: Table, *, filter: FilterSpec | None = None, align: bool = True,
    align_window_s: float = 0.5, bootstrap: int = 20000, seed: int = 0, clock: Clock | None = None,
) -> Evaluation:
    """Score one fixed ``table`` on every trial (no fitting), e.g. a shipped table.

    ``align``: shift each trial's reference by ``core.calibration.fitting.align_trial`` (searched within
    ``+-align_window_s`` seconds); otherwise no shift. With a ``clock`` (seconds, e.g.
    ``time.perf_counter``), ``timings`` holds ``align``, ``score`` (extraction and errors),
    ``summarise`` (pooling and bootstrap) and ``total``.
    """
    _check_trials(trials)
    t0 = _tick(clock)
    align_s = score_s = 0.0
    scores = []
    for trial in trials:
        ta = _tick(clock)
        shift = _align(trial, table, align_window_s) if align else 0.0
        tb = _tick(clock)
        scores.append(score_trial(trial, table, filter=filter, shift_s=shift))
        align_s, score_s = align_s + tb - ta, score_s + _tick(clock) - tb
    settings = {"table": f"{table.id} v{table.version} ({table.status})", "filter": _filter_text(filter),
                "alignment": f"per trial within +-{align_window_s:g} s" if align else "off"}
    tb = _tick(clock)
    ev = summarise(scores, channels=table.channels, label=table.id, mode="fixed",
                   bootstrap=bootstrap, seed=seed, settings=settings)
    if clock is None:
        return ev
    t1 = clock()
    timings = {"align": align_s, "score": score_s, "summarise": t1 - tb, "total": t1 - t0}
    return _with_timings(ev, timings)


def evaluate_loso(
    trials: Sequence[Trial], skeleton: Skeleton, *, fit: Fitter = fit_table,
    settings: FitSettings = _DEFAULT_FIT, template: str = "soma_gemx",
    filter: FilterSpec | None = None, bootstrap: int = 20000, seed: int = 0,
    clock: Clock | None = None,
) -> Evaluation:
    """Leave-one-subject-out: per subject, ``fit`` a table on the other subjects' trials only
    and score that subject's trials with it; every trial is scored exactly once.

    ``fit`` is called as ``fit(train, skeleton, template=, settings=, table_id="loso_<subject>")``;
    ``settings.align`` / ``align_window_s`` also govern the held-out trials' alignment
    (``core.calibration.fitting.align_trial`` against the fold's table). With a ``clock``, ``timings``
    adds ``fit`` (all folds; each ``Fold.fit_s``) to ``evaluate_table``'s phases.
    """
    _check_trials(trials)
    subjects = sorted({str(t.spec.subject) for t in trials}, key=_natural_key)
    if len(subjects) < 2:
        raise ValueError(f"leave-one-subject-out needs at least two subjects, got {subjects}")
    t0 = _tick(clock)
    folds: list[Fold] = []
    by_id: dict[str, TrialScore] = {}
    channels: dict[str, Channel] = {}  # the union over the folds' tables, in first-seen order
    fit_total = align_s = score_s = 0.0
    for subject in subjects:
        train = [t for t in trials if str(t.spec.subject) != subject]
        test = [t for t in trials if str(t.spec.subject) == subject]
        ta = _tick(clock)
        table = fit(train, skeleton, template=template, settings=settings,
                    table_id=f"loso_{_safe(subject)}").table
        fit_s = _tick(clock) - ta
        fit_total += fit_s
        channels |= {c.name: c for c in table.channels if c.name not in channels}
        for trial in test:
            ta = _tick(clock)
            shift = _align(trial, table, settings.align_window_s) if settings.align else 0.0
            tb = _tick(clock)
            by_id[trial.spec.id] = score_trial(trial, table, filter=filter, shift_s=shift)
            align_s, score_s = align_s + tb - ta, score_s + _tick(clock) - tb
        folds.append(Fold(subject=subject,
                          train_subjects=tuple(sorted({str(t.spec.subject) for t in train},
                                                      key=_natural_key)),
                          train_trials=tuple(t.spec.id for t in train),
                          test_trials=tuple(t.spec.id for t in test), table_id=table.id,
                          fit_s=fit_s if clock is not None else None))
    scores = [by_id[t.spec.id] for t in trials]
    described = {
        "template": template, "filter": _filter_text(filter),
        "alignment": f"per trial within +-{settings.align_window_s:g} s" if settings.align else "off",
        "fit settings": repr(settings),
    }
    tb = _tick(clock)
    ev = summarise(scores, channels=tuple(channels.values()), label=f"LOSO ({template})", mode="loso",
                   folds=folds, bootstrap=bootstrap, seed=seed, settings=described)
    if clock is None:
        return ev
    t1 = clock()
    timings = {"fit": fit_total, "align": align_s, "score": score_s, "summarise": t1 - tb,
               "total": t1 - t0}
    return _with_timings(ev, timings)


def _align(trial: Trial, table: Table, window_s: float) -> float:
    return float(align_trial(trial, table, window_s=window_s))


def _safe(subject: str) -> str:
    return "".join(ch if ch.isalnum() else "_" for ch in subject.lower())


def _with_timings(ev: Evaluation, timings: Mapping[str, float]) -> Evaluation:
    return replace(ev, timings=dict(timings))


# -- comparison ------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ChannelComparison:
    """One channel's pooled MAE under ``a`` and ``b`` and the paired difference ``b - a``."""

    name: str
    mae_a: float
    mae_b: float
    diff: Interval


@dataclass(frozen=True, slots=True)
class Comparison:
    """``b`` against ``a`` on the same trials, paired by subject (degrees; ``b - a`` < 0 means
    ``b`` is more accurate)."""

    label_a: str
    label_b: str
    subjects: tuple[str, ...]
    n_trials: int
    matched_channels: tuple[str, ...]  # matched channels both scored
    mae_a: float
    mae_b: float
    diff: Interval  # matched mean MAE, b - a
    share_b_worse: float  # fraction of draws with b - a > 0
    channels: tuple[ChannelComparison, ...]
    draws: int
    seed: int


def compare(a: Evaluation, b: Evaluation, *, bootstrap: int = 20000, seed: int = 0) -> Comparison:
    """Paired subject bootstrap of ``b - a``: one multiplicity matrix drives both evaluations.

    The matched mean is taken over the ``MATCHED_15`` channels that both score. Raises
    ``ValueError`` unless both scored exactly the same trials with the same subjects.
    """
    sa = {s.trial_id: s.subject for s in a.scores}
    sb = {s.trial_id: s.subject for s in b.scores}
    if sa != sb:
        only_a, only_b = sorted(set(sa) - set(sb)), sorted(set(sb) - set(sa))
        moved = sorted(i for i in set(sa) & set(sb) if sa[i] != sb[i])
        raise ValueError(f"compare: {a.label!r} and {b.label!r} must score the same trials: only in "
                         f"the first {only_a[:10]}, only in the second {only_b[:10]}, subject "
                         f"differs for {moved[:10]}")
    if bootstrap <= 0:
        raise ValueError(f"compare: bootstrap must be a positive number of draws, got {bootstrap}")
    names = [n for n in a.metrics if n in b.metrics]
    subjects = a.subjects
    Aa, _, Na = _subject_sums(a.scores, subjects, names)
    Ab, _, Nb = _subject_sums(b.scores, subjects, names)
    M = _multiplicities(len(subjects), bootstrap, seed)
    da, db = _ratio(M @ Aa, M @ Na), _ratio(M @ Ab, M @ Nb)
    pa, pb = _ratio(Aa.sum(0), Na.sum(0)), _ratio(Ab.sum(0), Nb.sum(0))
    cols = [names.index(n) for n in MATCHED_15 if n in names]
    diff_draws = _mean_over(db, cols) - _mean_over(da, cols)
    ma, mb = float(_mean_over(pa[None], cols)[0]), float(_mean_over(pb[None], cols)[0])
    finite = diff_draws[np.isfinite(diff_draws)]
    per = tuple(ChannelComparison(n, float(pa[k]), float(pb[k]),
                                  _interval(float(pb[k] - pa[k]), db[:, k] - da[:, k]))
                for k, n in enumerate(names))
    return Comparison(
        label_a=a.label, label_b=b.label, subjects=subjects, n_trials=len(sa),
        matched_channels=tuple(names[k] for k in cols), mae_a=ma, mae_b=mb,
        diff=_interval(mb - ma, diff_draws),
        share_b_worse=float((finite > 0).mean()) if len(finite) else math.nan,
        channels=per, draws=bootstrap, seed=seed,
    )


# -- reports ---------------------------------------------------------------------------------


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
