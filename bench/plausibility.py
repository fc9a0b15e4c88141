"""How much of a video's output the plausibility rule blanks, per channel (docs/conventions.md
"Plausibility"): the numbers behind "at most 1 % of a clinical channel's samples are blanked and
none beyond +-180 degrees remain".

Run: ``.venv/bin/python bench/plausibility.py [VIDEO] [--estimator SPEC] [--recording REC.npz]``
(default: the bundled demo clip, the default estimator). The video goes through exactly what
``python -m service process VIDEO --out x.csv`` runs (``service.cli.process.process_file``:
estimator, then ``core.extractor.extract_batch`` with the default 6 Hz filter); ``--recording``
re-extracts a saved estimator output (``process --keypoints REC.npz``) instead, in seconds.

Per channel (clinical first, then the informational ones with a range): ``n`` the defined
samples before the rule (valid frames, channel not undefined), ``blanked`` how many the rule
set to NaN and their percentage of ``n``, ``min``/``max`` of what remains, and ``was`` the
range before the rule (so what was removed can be seen). The last lines give the largest
blanked percentage of a clinical channel and the largest |value| left anywhere.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from core.extractor import AngleSeries, extract_batch  # noqa: E402
from core.io.recording import Recording, load_recording  # noqa: E402
from core.limits import load_joint_limits  # noqa: E402
from core.tables import Table, load_table  # noqa: E402


def series_pair(rec: Recording, table: Table) -> tuple[AngleSeries, AngleSeries]:
    """(blanked as every output is, values kept and only flagged) for the same recording."""
    kw = {"segments": rec.segments, "root": rec.root, "rest": rec.rest, "up": rec.up}
    out = extract_batch(table, rec.R, rec.t, **kw)  # type: ignore[arg-type]
    kept = extract_batch(table, rec.R, rec.t, blank=False, **kw)  # type: ignore[arg-type]
    return out, kept


def report(table: Table, out: AngleSeries, kept: AngleSeries) -> tuple[list[str], float, float]:
    """The printed table, the largest clinical blanked %, the largest |value| remaining."""
    limits = load_joint_limits()
    rows = [f"{'channel':<20} {'role':<13} {'n':>6} {'blanked':>8} {'%':>6} {'min':>8} {'max':>8}  "
            f"{'range':>13}  was"]
    worst_pct, worst_abs = 0.0, 0.0
    order = sorted(range(len(out.channels)), key=lambda k: out.channels[k].role != "clinical")
    for k in order:
        ch = out.channels[k]
        if ch.name not in limits:
            continue
        before = kept.angles[:, k]
        n = int(np.isfinite(before).sum())
        blanked = int(out.implausible[:, k].sum())
        left = out.angles[:, k][np.isfinite(out.angles[:, k])]
        pct = 100.0 * blanked / n if n else math.nan
        lo, hi = limits.range(ch.name)
        lo_s, hi_s = (f"{left.min():8.1f}", f"{left.max():8.1f}") if len(left) else ("-", "-")
        was = f"[{np.nanmin(before):.0f}, {np.nanmax(before):.0f}]" if n else "-"
        rows.append(f"{ch.name:<20} {ch.role:<13} {n:>6} {blanked:>8} {pct:>6.2f} {lo_s:>8} {hi_s:>8}  "
                    f"{f'[{lo:g}, {hi:g}]':>13}  {was}")
        if ch.role == "clinical" and n:
            worst_pct = max(worst_pct, pct)
        if len(left):
            worst_abs = max(worst_abs, float(np.abs(left).max()))
    return rows, worst_pct, worst_abs


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("video", nargs="?", type=Path, help="video file (default: the bundled demo clip)")
    p.add_argument("--estimator", help="estimator spec, as `service process --estimator` (default: "
                                       "its default)")
    p.add_argument("--mode", choices=("offline", "live"), default="offline")
    p.add_argument("--table", help="calibration table (default: the estimator's or the recording's)")
    p.add_argument("--recording", type=Path, help="re-extract a saved estimator output instead of a video")
    p.add_argument("--save", type=Path, help="also save the estimator output (.npz) for --recording")
    p.add_argument("--max-frames", type=int)
    args = p.parse_args()
    if args.recording is not None:
        rec = load_recording(args.recording)
        table = load_table(args.table or rec.table or "mediapipe_fit")
        what = f"recording {args.recording.name}"
    else:
        from core.io.recording import save_recording
        from service.assets import DEMO_CLIP
        from service.capture.estimators import create_estimator, default_estimator
        from service.cli.process import process_file

        video = args.video or DEMO_CLIP
        spec = args.estimator or default_estimator(args.mode)
        estimator = create_estimator(spec)
        try:
            result = process_file(video, estimator, table=args.table, max_frames=args.max_frames,
                                  mode=args.mode)
        finally:
            estimator.close()
        rec, table = result.recording, result.table
        if args.save is not None:
            save_recording(args.save, rec, float32=True)
        what = (f"{video.name}, estimator {spec} ({args.mode}), {result.frames} frames, "
                f"person in {result.valid}")
    out, kept = series_pair(rec, table)
    rows, worst_pct, worst_abs = report(table, out, kept)
    print(f"{what}; table {table.id} ({table.status}); Butterworth 6 Hz; "
          "rule: docs/conventions.md Plausibility")
    print("\n".join(rows))
    print(f"largest blanked share of a clinical channel: {worst_pct:.2f} %")
    print(f"largest |value| remaining: {worst_abs:.1f} deg")


if __name__ == "__main__":
    main()
