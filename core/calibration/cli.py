"""Command line: fit calibration tables and measure their held-out accuracy (paper 2.3-2.4).

    python -m core.calibrate fit MANIFEST --skeleton SOMA --out calibrations/NAME.json [--loso]
    python -m core.calibrate evaluate MANIFEST --loso --skeleton SOMA [--report-dir DIR]
    python -m core.calibrate evaluate MANIFEST --table soma_gemx [--report-dir DIR]
    python -m core.calibrate compare MANIFEST --table A --table B [--report-dir DIR]
    python -m core.calibrate compare MANIFEST --loso --skeleton SOMA --table B
    python -m core.calibrate compare GEMX.csv --loso --skeleton SOMA \
        --against SAM3D.csv --loso-b --skeleton-b MHR          # two estimators, same trials

``fit`` fits the production table on every subject; with ``--loso`` it also runs the
leave-one-subject-out evaluation, writes its held-out metrics into the table (provenance and
each channel's ``heldout``) and the reports beside the table, and judges every clinical channel
by the held-out thresholds (``core.calibration.thresholds``; ``--max-mae``, ``--min-r``): a
failing channel is demoted to informational, and the table is ``validated`` only when at least
one channel passes (else ``uncalibrated``); the console lists each verdict with its reason. ``evaluate``
and ``compare`` write ``report.md`` and ``report*.csv`` to ``--report-dir``, or print the
Markdown. The manifest format is ``core.calibration.trials``'; ``--skeleton`` takes a shipped body model
(``SOMA``), a shipped skeleton file name (``soma``) or a skeleton ``.json`` path.

Exit status 0 on success, 2 on bad input (the message names the trial, file or field).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from core.calibration.fitting import FitSettings, fit_table, write_table
from core.calibration.thresholds import DEFAULT_THRESHOLDS, ValidationThresholds
from core.calibration.trials import Trial, TrialError, check_segments, load_manifest, load_trials
from core.calibration.validation import (
    Comparison,
    Evaluation,
    compare,
    comparison_csv,
    comparison_markdown,
    evaluate_loso,
    evaluate_table,
    to_csv,
    to_markdown,
    trials_csv,
)
from core.filters import FilterSpec
from core.io.recording import RecordingError
from core.tables import (
    SchemaError,
    Skeleton,
    Table,
    load_skeleton,
    load_table,
    shipped_skeletons,
)

Clock = Callable[[], float]


def resolve_skeleton(text: str) -> Skeleton:
    """A shipped body model (``SOMA``, any case), a shipped skeleton file stem (``soma``) or a
    skeleton ``.json`` path."""
    path = Path(text)
    if path.suffix == ".json" or path.exists():
        return load_skeleton(path)
    known = shipped_skeletons()
    by_name = {k.lower(): v for k, v in known.items()} | {v.stem.lower(): v for v in known.values()}
    if text.lower() in by_name:
        return load_skeleton(by_name[text.lower()])
    raise SchemaError(f"unknown skeleton {text!r}: shipped body models are {sorted(known)}, or give "
                      "a skeleton .json path (format in calibrations/README.md)")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m core.calibrate", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)

    def common(q: argparse.ArgumentParser) -> None:
        q.add_argument("manifest", type=Path, help="trial manifest, .csv or .json")
        q.add_argument("--skeleton", help="body model name, shipped skeleton file name or .json path")
        q.add_argument("--template", default="soma_gemx",
                       help="table the fit starts from: channels, joints, roles (default soma_gemx)")
        q.add_argument("--report-dir", type=Path, help="write report.md and report*.csv here")
        q.add_argument("--bootstrap", type=int, default=20000,
                       help="subject-bootstrap draws for the intervals (default 20000; 0: none)")
        q.add_argument("--seed", type=int, default=0, help="seed of the bootstrap and the fit (default 0)")
        q.add_argument("--no-align", action="store_true",
                       help="do not align each trial's reference in time (shift 0)")
        q.add_argument("--align-window", type=float, default=0.5,
                       help="largest alignment shift searched, seconds (default 0.5)")
        q.add_argument("--no-filter", action="store_true",
                       help="score unfiltered angles (default: the deployed 6 Hz Butterworth)")
        q.add_argument("--title", default="", help="report (and table) title")

    f = sub.add_parser("fit", help="fit the production table on every subject")
    common(f)
    f.add_argument("--out", type=Path, required=True, help="table to write (calibrations/NAME.json)")
    f.add_argument("--id", help="table id (default: the --out file name)")
    f.add_argument("--version", default="1.0.0", help="table version (default 1.0.0)")
    f.add_argument("--estimator", default="", help="the estimator the table is for")
    f.add_argument("--dataset", default="", help="provenance: the dataset the trials come from")
    f.add_argument("--loso", action="store_true",
                   help="also evaluate leave-one-subject-out and store the held-out metrics")
    f.add_argument("--max-mae", type=float, metavar="DEG",
                   help=f"with --loso: largest held-out MAE of a clinical channel, degrees "
                        f"(default {DEFAULT_THRESHOLDS.max_mae_deg:g})")
    f.add_argument("--min-r", type=float, metavar="R",
                   help=f"with --loso: smallest held-out r of a clinical channel "
                        f"(default {DEFAULT_THRESHOLDS.min_r:g})")
    e = sub.add_parser("evaluate", help="held-out (--loso) or fixed-table (--table) accuracy")
    common(e)
    e.add_argument("--loso", action="store_true", help="leave-one-subject-out fit and score")
    e.add_argument("--table", help="score this fixed table instead (shipped id or .json path)")
    c = sub.add_parser("compare", help="paired subject-bootstrap comparison of two evaluations")
    common(c)
    c.add_argument("--loso", action="store_true", help="the first side is the LOSO evaluation")
    c.add_argument("--table", action="append", default=[],
                   help="a fixed table (twice: A then B; once with --loso: B)")
    c.add_argument("--against", type=Path, metavar="MANIFEST_B",
                   help="side B's trials from this manifest (another estimator's recordings of the same "
                        "trials and subjects); B is then --table B, or --loso-b --skeleton-b S")
    c.add_argument("--skeleton-b", help="side B's skeleton (with --against; default: side A's)")
    c.add_argument("--loso-b", action="store_true", help="side B is the LOSO evaluation on --skeleton-b")
    return p


def _settings(args: argparse.Namespace) -> FitSettings:
    return FitSettings(align=not args.no_align, align_window_s=args.align_window, seed=args.seed)


def _filter(args: argparse.Namespace) -> FilterSpec | None:
    return FilterSpec(kind="none") if args.no_filter else None


def _trials(args: argparse.Namespace, skeleton: Skeleton | None) -> list[Trial]:
    trials = load_trials(load_manifest(args.manifest))
    if skeleton is not None:
        for trial in trials:
            check_segments(trial, skeleton)
    return trials


def _skeleton(args: argparse.Namespace, *, required: bool) -> Skeleton | None:
    if args.skeleton is None:
        if required:
            raise ValueError(f"{args.command}: --skeleton is required here")
        return None
    return resolve_skeleton(args.skeleton)


def _loso(args: argparse.Namespace, trials: list[Trial], skeleton: Skeleton,
          clock: Clock | None) -> Evaluation:
    return evaluate_loso(trials, skeleton, settings=_settings(args), template=args.template,
                         filter=_filter(args), bootstrap=args.bootstrap, seed=args.seed, clock=clock)


def _fixed(args: argparse.Namespace, trials: list[Trial], table: Table, clock: Clock | None) -> Evaluation:
    return evaluate_table(trials, table, filter=_filter(args), align=not args.no_align,
                          align_window_s=args.align_window, bootstrap=args.bootstrap, seed=args.seed,
                          clock=clock)


def _write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="utf-8")
    return path


def _write_reports(directory: Path, prefix: str, ev: Evaluation, title: str) -> list[Path]:
    out = [_write(directory / f"{prefix}.md", to_markdown(ev, title=title)),
           _write(directory / f"{prefix}.csv", to_csv(ev)),
           _write(directory / f"{prefix}_trials.csv", trials_csv(ev))]
    if ev.by_activity:
        out.append(_write(directory / f"{prefix}_by_activity.csv", to_csv(ev, by_activity=True)))
    return out


def _headline(ev: Evaluation) -> str:
    b = ev.bootstrap
    ci = "" if b is None else f" (95% CI {b.mae_matched.low:.2f}-{b.mae_matched.high:.2f})"
    return (f"{ev.label}: {len(ev.scores)} trials, {len(ev.subjects)} subjects; matched "
            f"{len(ev.matched.channels)}-DOF MAE {ev.matched.mae:.2f} deg{ci}, cMAE {ev.matched.cmae:.2f}, "
            f"r {ev.matched.r:.3f}")


def _thresholds(args: argparse.Namespace) -> ValidationThresholds:
    if not args.loso and (args.max_mae is not None or args.min_r is not None):
        raise ValueError("fit: --max-mae and --min-r judge the held-out evaluation: add --loso")
    d = DEFAULT_THRESHOLDS
    try:
        return replace(d, max_mae_deg=d.max_mae_deg if args.max_mae is None else args.max_mae,
                       min_r=d.min_r if args.min_r is None else args.min_r)
    except ValueError as exc:
        raise ValueError(f"fit: --max-mae / --min-r: {exc}") from None


def _numbers(heldout: Mapping[str, Any]) -> str:
    mae = f"MAE {heldout['mae_deg']:.2f} deg" if "mae_deg" in heldout else "no MAE"
    return f"{mae}, r {heldout['r']:.3f}" if "r" in heldout else f"{mae}, r undefined"


def _acceptance_lines(document: Mapping[str, Any], heldout: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """The console's verdicts: thresholds, one line per clinical output channel, the status."""
    record = document["provenance"]["acceptance"]
    thresholds = ValidationThresholds.from_mapping(record["thresholds"])
    lines = [f"held-out thresholds: {thresholds.describe()}; evaluation {record['evaluation']}"]
    demoted = set(record["demoted"])
    for out, verdict in record["channels"].items():
        if verdict["pass"]:
            lines.append(f"  pass  {out:<22} {_numbers(heldout.get(out, {}))}")
        else:
            lines.append(f"  FAIL  {out:<22} {'; '.join(verdict['reasons'])} -> "
                         f"{verdict['channel']} demoted to informational")
    if document["status"] == "validated":
        lines.append(f"status validated: {len(record['clinical'])} clinical channel(s) pass, "
                     f"{len(demoted)} demoted to informational")
    else:
        lines.append(f"NOT VALIDATED: {record['reason']}; the table is written as "
                     f"{document['status']!r} and is not clinical")
    return lines


def run_fit(args: argparse.Namespace, clock: Clock | None) -> None:
    skeleton = _skeleton(args, required=True)
    assert skeleton is not None
    thresholds = _thresholds(args)
    trials = _trials(args, skeleton)
    ev = _loso(args, trials, skeleton, clock) if args.loso else None
    provenance: dict[str, Any] = {"dataset": args.dataset} if args.dataset else {}
    if ev is not None:  # fit_table judges the channels and sets the status (fitting.acceptance)
        provenance |= {"validation": ev.validation_text(), "metrics": ev.metrics_for_provenance()}
    heldout = None if ev is None else ev.heldout_for_channels()
    result = fit_table(trials, skeleton, template=args.template, settings=_settings(args),
                       table_id=args.id or args.out.stem, version=args.version, title=args.title,
                       estimator=args.estimator, provenance=provenance or None, heldout=heldout,
                       thresholds=thresholds)
    table = result.table
    write_table(args.out, result.document)
    print(f"wrote {args.out} ({table.id} v{table.version}, {table.status}, {len(table.channels)} channels, "
          f"fitted on {len(trials)} trials of {len({t.spec.subject for t in trials})} subjects)")
    if ev is not None and heldout is not None:
        title = args.title or f"Held-out (LOSO) accuracy of {table.id}"
        paths = _write_reports(args.report_dir or args.out.parent, f"{args.out.stem}.loso", ev, title)
        print(_headline(ev))
        print("\n".join(_acceptance_lines(result.document, heldout)))
        print("reports: " + ", ".join(str(p) for p in paths))


def run_evaluate(args: argparse.Namespace, clock: Clock | None) -> None:
    if args.loso == (args.table is not None):
        raise ValueError("evaluate: give exactly one of --loso (with --skeleton) or --table")
    skeleton = _skeleton(args, required=args.loso)
    if args.loso:
        assert skeleton is not None
        ev = _loso(args, _trials(args, skeleton), skeleton, clock)
        title = args.title or f"Held-out (LOSO) accuracy, template {args.template}"
    else:
        table = load_table(args.table, skeleton=skeleton)
        ev = _fixed(args, _trials(args, table.skeleton), table, clock)
        title = args.title or f"Accuracy of table {table.id} v{table.version}"
    if args.report_dir is None:
        print(to_markdown(ev, title=title), end="")
        return
    paths = _write_reports(args.report_dir, "report", ev, title)
    print(_headline(ev))
    print("reports: " + ", ".join(str(p) for p in paths))


def run_compare(args: argparse.Namespace, clock: Clock | None) -> None:
    b_loso = bool(args.loso_b)
    if b_loso and args.skeleton_b is None:
        raise ValueError("compare: --loso-b needs --skeleton-b")
    want = (0 if args.loso else 1) + (0 if b_loso else 1)
    if len(args.table) != want:
        raise ValueError("compare: give --table A --table B, or --loso --skeleton S --table B, or with "
                         "--loso-b --skeleton-b S for a LOSO side B "
                         f"(expected {want} --table, got {len(args.table)})")
    skeleton = _skeleton(args, required=args.loso)
    if args.loso:
        assert skeleton is not None
        a = _loso(args, _trials(args, skeleton), skeleton, clock)
    else:
        table_a = load_table(args.table[0], skeleton=skeleton)
        a = _fixed(args, _trials(args, skeleton or table_a.skeleton), table_a, clock)
    b = _side_b(args, skeleton, clock, b_loso)
    cmp = compare(a, b, bootstrap=args.bootstrap, seed=args.seed)
    text = _comparison_report(cmp, a, b)
    if args.report_dir is None:
        print(text, end="")
        return
    d = args.report_dir
    paths = [_write(d / "report.md", text), _write(d / "report.csv", comparison_csv(cmp)),
             _write(d / "report_a.csv", to_csv(a)), _write(d / "report_b.csv", to_csv(b))]
    if a.by_activity:
        paths += [_write(d / "report_a_by_activity.csv", to_csv(a, by_activity=True)),
                  _write(d / "report_b_by_activity.csv", to_csv(b, by_activity=True))]
    print(f"{cmp.label_b} - {cmp.label_a}: matched MAE {cmp.diff.value:+.2f} deg "
          f"(95% CI {cmp.diff.low:+.2f} to {cmp.diff.high:+.2f})")
    print("reports: " + ", ".join(str(p) for p in paths))


def _side_b(args: argparse.Namespace, skeleton: Skeleton | None, clock: Clock | None, loso: bool
            ) -> Evaluation:
    """Side B: the same manifest, or ``--against``'s; a fixed table, or LOSO on its skeleton."""
    manifest = args.against if args.against is not None else args.manifest
    if loso:
        skeleton_b = resolve_skeleton(args.skeleton_b)
        trials = load_trials(load_manifest(manifest))
        for trial in trials:
            check_segments(trial, skeleton_b)
        return _loso(args, trials, skeleton_b, clock)
    skel = resolve_skeleton(args.skeleton_b) if args.skeleton_b else skeleton
    table_b = load_table(args.table[-1], skeleton=skel)
    trials = load_trials(load_manifest(manifest))
    for trial in trials:
        check_segments(trial, table_b.skeleton)
    return _fixed(args, trials, table_b, clock)


def _comparison_report(cmp: Comparison, a: Evaluation, b: Evaluation) -> str:
    """The comparison, then each side's own report one heading level down."""
    def demote(text: str) -> str:
        return "\n".join("#" + line if line.startswith("#") else line for line in text.splitlines())

    return "\n".join([comparison_markdown(cmp), demote(to_markdown(a, title=f"A: {a.label}")),
                      "", demote(to_markdown(b, title=f"B: {b.label}"))]) + "\n"


def main(argv: Sequence[str] | None = None, *, clock: Clock | None = None) -> int:
    """Run the command line; ``clock`` (e.g. ``time.perf_counter``) adds timings to reports."""
    args = parser().parse_args(argv)
    commands = {"fit": run_fit, "evaluate": run_evaluate, "compare": run_compare}
    try:
        commands[args.command](args, clock)
    except (TrialError, SchemaError, RecordingError, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


def cli() -> int:
    """The console entry point: ``main`` with the wall clock, so reports say how long runs took."""
    return main(clock=time.perf_counter)


if __name__ == "__main__":
    sys.exit(cli())
