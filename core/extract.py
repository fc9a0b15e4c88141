"""Command line: clinical angles from a rotation recording, written as ``.mot`` or ``.csv``.

    python -m core.extract RECORDING.npz [--table soma_gemx] --out angles.mot [--no-filter]

Exit status 0 on success, 2 on bad input (the message says which file and field).
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from core.extractor import AngleSeries, extract_batch
from core.filters import FilterSpec
from core.io.motfile import write_angles
from core.io.recording import Recording, RecordingError, load_recording
from core.pelvis import PelvisSpec
from core.tables import SchemaError, Table, load_table


def _vector(text: str) -> tuple[float, float, float]:
    try:
        x, y, z = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected three numbers like 0,-1,0, got {text!r}") from None
    return x, y, z


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m core.extract", description=__doc__.splitlines()[0])
    p.add_argument("recording", type=Path, help="rotation recording (.npz, see core/io/recording.py)")
    p.add_argument("--table", help="shipped table id (e.g. soma_gemx) or a .json path "
                   "(default: the recording's own 'table' key)")
    p.add_argument("--out", type=Path, required=True, help="output file: .mot (OpenSim) or .csv")
    p.add_argument("--no-filter", action="store_true", help="write unfiltered angles")
    p.add_argument("--filter", choices=("butterworth", "one_euro", "none"), default="butterworth")
    p.add_argument("--cutoff-hz", "--cutoff", dest="cutoff", type=float, default=6.0,
                   help="Butterworth cut-off in Hz (default 6)")
    p.add_argument("--up", type=_vector, help="world up axis x,y,z (default: recording, then skeleton)")
    p.add_argument("--min-speed", type=float, default=0.3,
                   help="walking speed (m/s) below which pelvis_rotation is undefined (default 0.3)")
    p.add_argument("--quiet", action="store_true", help="print nothing on success")
    return p


def run(args: argparse.Namespace) -> AngleSeries:
    rec = load_recording(args.recording)
    table_id: str | None = args.table if args.table is not None else rec.table
    if table_id is None:
        raise RecordingError(f"{args.recording.name}: names no table: pass --table")
    table = load_table(table_id)
    spec = FilterSpec(kind="none" if args.no_filter else args.filter, cutoff_hz=args.cutoff)
    up = args.up if args.up is not None else rec.up
    if rec.rest is None and table.skeleton.rest_pose == "from_stream":
        raise RecordingError(f"{args.recording.name}: rest: required key is missing: table "
                             f"{table.id!r} ({table.body_model}) needs the body model's rest pose")
    series = extract_batch(table, rec.R, rec.t, segments=rec.segments, root=rec.root,
                           rest=rec.rest, up=up, filter=spec,
                           pelvis=PelvisSpec(min_speed_m_s=args.min_speed))
    names = [c.name for c in series.channels]
    write_angles(args.out, series.t, series.angles, names)
    if not args.quiet:
        print(summary(table, rec, series, args.out))
    return series


def summary(table: Table, rec: Recording, series: AngleSeries, out: Path) -> str:
    n, ok = len(series.t), int(series.valid.sum())
    lines = [f"{rec.n_frames} frames, {ok} valid, {n - ok} rejected -> {out}"]
    if rec.source:
        lines.append(f"recording: {rec.source}")
    if rec.source.lower().startswith("synthetic"):
        lines.append("  SYNTHETIC INPUT: these numbers demonstrate the pipeline, they measure nobody")
    reasons = Counter(r for r in series.reasons if r)
    lines += [f"  rejected {count}x: {why}" for why, count in reasons.most_common(5)]
    f = series.filter
    rate = f"{f.design_rate_hz:.1f} Hz" if f.design_rate_hz else "unknown rate"
    filt = (f"{f.kind} {f.effective_cutoff_hz:.2f} Hz" if f.kind == "butterworth" and f.effective_cutoff_hz
            else f.kind)
    lines.append(f"sampling {rate}; filter {filt}{'; ' + f.note if f.note else ''}")
    if table.is_clinical:
        lines.append(f"table {table.id} v{table.version} ({table.status}): clinical channels "
                     f"{sum(c.clinical for c in series.channels)} of {len(series.channels)}")
    else:
        lines.append(f"table {table.id} v{table.version} is {table.status}: NOT VALIDATED, "
                     "no channel is clinical")
    valid = series.angles[series.valid]
    for ch, col in zip(series.channels, valid.T, strict=True):
        if ch.role == "clinical" and np.isfinite(col).any():
            lines.append(f"  {ch.name:18s} {np.nanmin(col):8.1f} .. {np.nanmax(col):6.1f} deg")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        run(args)
    except (SchemaError, RecordingError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
