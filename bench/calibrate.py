"""Leave-one-subject-out evaluation speed, phase by phase, on a synthetic cohort.

Run: ``.venv/bin/python bench/calibrate.py`` (defaults: 9 subjects x 10 trials x 20 s at 60 Hz,
the size of the paper's matched envelope). Prints the seconds spent generating the dataset,
loading it (manifest, recordings, references), fitting each fold, aligning and scoring the
held-out trials, and the 20,000-draw subject bootstrap, then which phase dominates. Synthetic
data: the numbers time the pipeline, they measure nobody.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from core.calibration.synthetic_dataset import make_synthetic_dataset
from core.calibration.trials import load_manifest, load_trials
from core.calibration.validation import evaluate_loso


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--subjects", type=int, default=9)
    p.add_argument("--trials", type=int, default=10, help="trials per subject")
    p.add_argument("--duration", type=float, default=20.0, help="seconds per trial")
    p.add_argument("--rate", type=float, default=60.0, help="recording rate, Hz")
    p.add_argument("--bootstrap", type=int, default=20000)
    args = p.parse_args()
    clock = time.perf_counter
    phases: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        t0 = clock()
        data = make_synthetic_dataset(Path(tmp), subjects=args.subjects, trials_per_subject=args.trials,
                                      duration_s=args.duration, rate_hz=args.rate)
        phases["generate dataset"] = clock() - t0
        t0 = clock()
        trials = load_trials(load_manifest(data.manifest))
        phases["load trials"] = clock() - t0
    ev = evaluate_loso(trials, data.skeleton, bootstrap=args.bootstrap, clock=clock)
    for fold in ev.folds:
        phases[f"fit fold {fold.subject} ({len(fold.train_trials)} trials)"] = fold.fit_s or 0.0
    phases["align held-out trials"] = ev.timings["align"]
    phases["extract + score"] = ev.timings["score"]
    phases[f"pool + bootstrap ({args.bootstrap} draws)"] = ev.timings["summarise"]
    total = sum(phases.values())
    frames = sum(s.n_frames for s in ev.scores)
    print(f"{len(trials)} trials ({frames} frames) of {args.subjects} subjects, "
          f"{args.duration:g} s at {args.rate:g} Hz; {len(ev.folds)} folds")
    for name, seconds in phases.items():
        print(f"  {name:36s} {seconds:8.2f} s  {100 * seconds / total:5.1f} %")
    fits = sum(f.fit_s or 0.0 for f in ev.folds)
    print(f"  {'total':36s} {total:8.2f} s")
    groups = {"fitting": fits, "generating": phases["generate dataset"], "loading": phases["load trials"],
              "aligning": ev.timings["align"], "scoring": ev.timings["score"],
              "bootstrap": ev.timings["summarise"]}
    top = max(groups, key=lambda k: groups[k])
    print(f"dominated by {top}: {groups[top]:.1f} s of {total:.1f} s")
    print(f"matched 15-DOF MAE {ev.matched.mae:.2f} deg (synthetic data: a pipeline check, not a "
          "measurement)")


if __name__ == "__main__":
    main()
