"""Calibration fit speed: one ``fit_table`` over a synthetic cohort, phase by phase.

Run: ``.venv/bin/python bench/fit.py`` (defaults: 8 training subjects x 10 trials x 20 s at
60 Hz, one LOSO fold of the paper's 9-subject cohort, plus one held-out subject). Prints the
seconds of dataset generation, loading and the fit (motions + per-trial alignment, phases 1-2,
phase 3), the held-out subject's MAE per channel group and how far the twist axes landed from
the truth's. Synthetic data: the numbers time the pipeline, they measure nobody.
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

import numpy as np

from core.calibration.fitting import FitSettings, align_trial, fit_table
from core.calibration.synthetic_dataset import make_synthetic_dataset
from core.calibration.trials import load_trials, reference_at
from core.extractor import extract_batch
from core.filters import FilterSpec


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--subjects", type=int, default=8, help="training subjects (one more is held out)")
    p.add_argument("--trials", type=int, default=10, help="trials per subject")
    p.add_argument("--duration", type=float, default=20.0, help="seconds per trial")
    p.add_argument("--rate", type=float, default=60.0, help="recording rate, Hz")
    p.add_argument("--search-frames", type=int, default=FitSettings().search_frames)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    clock = time.perf_counter
    with tempfile.TemporaryDirectory() as tmp:
        t0 = clock()
        data = make_synthetic_dataset(Path(tmp), subjects=args.subjects + 1, trials_per_subject=args.trials,
                                      duration_s=args.duration, rate_hz=args.rate, seed=args.seed)
        t1 = clock()
        trials = load_trials(data.trials)
        t2 = clock()
    held_out = f"S{args.subjects + 1:02d}"
    train = [t for t in trials if t.spec.subject != held_out]
    test = [t for t in trials if t.spec.subject == held_out]
    frames = sum(t.recording.n_frames for t in train)
    settings = FitSettings(search_frames=args.search_frames, seed=args.seed)
    t3 = clock()
    res = fit_table(train, data.skeleton, table_id="bench_fit", settings=settings, clock=clock)
    fit_s = clock() - t3
    print(f"fit: {len(train)} trials ({frames} frames) of {args.subjects} subjects, {args.duration:g} s "
          f"at {args.rate:g} Hz; search on {args.search_frames} frames per joint")
    print(f"  {'generate dataset (not the fit)':34s} {t1 - t0:7.2f} s")
    print(f"  {'load trials (not the fit)':34s} {t2 - t1:7.2f} s")
    for phase, seconds in res.diagnostics["timings_s"].items():
        print(f"  {phase:34s} {seconds:7.2f} s  {100 * seconds / fit_s:5.1f} %")
    print(f"  {'one fit, total':34s} {fit_s:7.2f} s")
    print(f"  a 9-fold LOSO would spend about {9 * fit_s / 60:.1f} min fitting")
    err = [abs(res.shifts[k] - data.shifts[k]) * 1e3 for k in res.shifts]
    print(f"shifts vs truth: max {max(err):.2f} ms, mean {float(np.mean(err)):.2f} ms")
    truth = {j.name: j for j in data.truth.joints}
    for joint in res.table.joints:
        cos = min(abs(float(np.dot(joint.e1, truth[joint.name].e1))), 1.0)
        diag = res.diagnostics["joints"][joint.name]
        print(f"  {joint.name:9s} e1 {math.degrees(math.acos(cos)):6.2f} deg from the truth's "
              f"(candidate {diag['e1_candidate']}, tilt {diag['tilt_deg']['e1']:.1f} deg)")
    errors: dict[str, list[float]] = {}
    for trial in test:
        rec = trial.recording
        shift = align_trial(trial, res.table)
        series = extract_batch(res.table, rec.R, rec.t, segments=rec.segments, root=rec.root,
                               rest=rec.rest, filter=FilterSpec(kind="none"))
        ref = reference_at(trial, rec.t, shift)
        for k, ch in enumerate(series.channels):
            if ch.name in ref and ch.role == "clinical":
                e = series.angles[:, k] - ref[ch.name]
                errors.setdefault(ch.name, []).extend(np.abs(e[np.isfinite(e)]).tolist())
    mae = {name: float(np.mean(v)) for name, v in errors.items() if v}
    print(f"held-out subject {held_out}: clinical MAE mean {np.mean(list(mae.values())):.2f} deg, "
          f"worst {max(mae, key=lambda n: mae[n])} {max(mae.values()):.2f} deg (rotation noise "
          f"{data.noise_deg:g} deg)")


if __name__ == "__main__":
    main()
