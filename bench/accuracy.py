"""Accuracy on a real trial with an OpenSim reference: this project beside naive 3-point angles.

    .venv/bin/python bench/accuracy.py [--data DIR] [--scorer PATH] [--models full,heavy] [--no-ensemble]

For each view (``cam*.mp4`` in ``--data``, default ``../shared/data/balancing-dev``) and each
MediaPipe model, MediaPipe runs once over the video (as ``python -m service process`` does: the
same landmarker, frames and media times); then, from those landmarks:

- ``offline``: the body-model fit over the whole recording (``service process --mode offline``);
- ``live``: the causal fit, as the live worker runs it;
- ``offline f-30%`` / ``f+30%``: the offline fit with the assumed focal length changed;
- ``rig``: the landmark rig (``mediapipe:rig``);
- ``naive``: the scorer's naive 3-point formulas on the same MediaPipe world landmarks;
- ``fit 3-point``: those formulas on the offline fit's own skeleton markers (a diagnostic: the
  same fitted poses read as unsigned 3-point angles instead of through the table, which shows
  how much of an error is the fitted limb's 3D angle and how much its split into flexion and
  ab/adduction).

Every variant goes through the same extractor (6 Hz causal Butterworth) and is scored by the
trial's own scorer (``--scorer``, default ``../shared/tools/score_balancing.py``) at its best
lag. With both full and heavy among ``--models``, a last block per view scores their ensemble
(``mediapipe:full+heavy``: the offline fit on both models' combined landmarks, from the same
MediaPipe runs): its ``offline`` row is what ``python -m service process VIDEO`` writes with its
defaults, and ``full``'s ``live`` row what ``--mode live`` writes. Printed: mean MAE per view
and variant, then MAE (n) per channel. Nothing here is fitted to the reference: it is read
only to score. Exits with a message when the data is absent (users and CI do not have it).
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import tempfile
import time
from pathlib import Path
from types import ModuleType, SimpleNamespace
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from core.bodyfit import BodyFitter, FitFrame, fit_sequence  # noqa: E402
from core.bodyfit.kinematics import Kinematics  # noqa: E402
from core.bodyfit.skeleton import MARKERS, BodyShape, estimate_shape  # noqa: E402
from core.extractor import extract_batch  # noqa: E402
from core.filters import FilterSpec  # noqa: E402
from core.io.motfile import write_angles  # noqa: E402
from core.rig.landmark_rig import SEGMENTS, rig_rotations  # noqa: E402
from core.tables import load_table  # noqa: E402
from service.capture.estimators.mediapipe import Landmarks, MediaPipeLandmarker  # noqa: E402
from service.capture.estimators.mediapipe_ensemble import ensemble_landmarks  # noqa: E402
from service.capture.estimators.mediapipe_fit import observation_of  # noqa: E402
from service.cli.process import _frames  # noqa: E402

DEFAULT_DATA = ROOT.parent / "shared" / "data" / "balancing-dev"
DEFAULT_SCORER = ROOT.parent / "shared" / "tools" / "score_balancing.py"
FAMILIES = ("knee_angle", "hip_flexion", "ankle_angle", "elbow_flex")


def landmarks(video: Path, model: str) -> tuple[np.ndarray, list[Landmarks | None], float]:
    """Media times, MediaPipe landmarks per frame, and seconds per frame."""
    marker = MediaPipeLandmarker(model=model)
    times, marks = [], []
    start = time.perf_counter()
    try:
        for frame in _frames(video, None):
            times.append(frame.t)
            marks.append(marker.detect(frame.image))
    finally:
        marker.close()
    return np.array(times), marks, (time.perf_counter() - start) / max(1, len(times))


def angles_mot(out: Path, table: str, R: np.ndarray, t: np.ndarray, root: np.ndarray | None) -> Path:
    series = extract_batch(load_table(table), R, t, segments=SEGMENTS, root=root,
                           filter=FilterSpec(kind="butterworth", cutoff_hz=6.0))
    write_angles(out, series.t, series.angles, [c.name for c in series.channels])
    return out


def fitted_markers(fits: list[FitFrame], shape: BodyShape) -> np.ndarray:
    """The fitted skeleton's markers as MediaPipe-indexed points ``[T, 33, 3]`` (camera frame,
    metres; NaN where a frame or landmark has none)."""
    kin = Kinematics(shape)
    out = np.full((len(fits), 33, 3), np.nan)
    for i, fit in enumerate(fits):
        if fit.valid and fit.pose is not None:
            X = kin.pose(fit.pose.R_root, fit.pose.t_root, fit.pose.q).markers
            out[i, [lm for lm, _, _ in MARKERS]] = X
    return out


def variants(t: np.ndarray, marks: list[Landmarks | None], out: Path, *, offline_only: bool = False
             ) -> tuple[dict[str, Path], np.ndarray]:
    """Each variant's angles written as a .mot under ``out``, and the offline fit's markers;
    ``offline_only``: the offline fits alone (no live fit, no rig)."""
    files: dict[str, Path] = {}
    markers = np.full((len(t), 33, 3), np.nan)
    for label, factor in (("offline", 0.9), ("offline f-30%", 0.63), ("offline f+30%", 1.17)):
        obs = [None if m is None else observation_of(m, focal_factor=factor) for m in marks]
        seen = [o for o in obs if o is not None]
        shape = (estimate_shape(np.stack([o.world for o in seen]), np.stack([o.visibility for o in seen]))
                 if seen else None)
        fits = fit_sequence(t, obs, shape=shape)
        files[label] = angles_mot(out / f"{label}.mot", "mediapipe_fit", np.stack([f.R for f in fits]), t,
                                  np.stack([f.root for f in fits]))
        if label == "offline" and shape is not None:
            markers = fitted_markers(fits, shape)
    if offline_only:
        return files, markers
    fitter, R, root = BodyFitter(), [], []
    for ti, m in zip(t, marks, strict=True):
        if m is None:
            fitter.reset()
            R.append(np.full((len(SEGMENTS), 3, 3), np.nan))
            root.append(np.full(3, np.nan))
            continue
        fit = fitter.fit(float(ti), observation_of(m))
        R.append(fit.R)
        root.append(fit.root)
    files["live"] = angles_mot(out / "live.mot", "mediapipe_fit", np.stack(R), t, np.stack(root))
    world = np.stack([np.full((33, 3), np.nan) if m is None else m.world[:, :3] for m in marks])
    files["rig"] = angles_mot(out / "rig.mot", "mediapipe_landmarks", rig_rotations(world), t, None)
    return files, markers


def load_scorer(path: Path) -> ModuleType:
    spec = importlib.util.spec_from_file_location("score_balancing", path)
    if spec is None or spec.loader is None:
        raise SystemExit(f"cannot load the scorer {path}")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def score(scorer: ModuleType, files: dict[str, Path], world: np.ndarray, markers: np.ndarray
          ) -> dict[str, Any]:
    ref = scorer.load_reference(scorer.DEFAULT_REF)
    n = len(next(iter(ref.values())))
    args = SimpleNamespace(max_shift=10, lag=None)
    out = {label: scorer.score_all(scorer.load_prediction(str(p), n, 60.0, False), ref, args)
           for label, p in files.items()}
    for label, points in (("naive", world), ("fit 3-point", markers)):
        pred = {}
        for c, v in scorer.naive_angles(points).items():
            w = np.full(n, np.nan)
            k = min(n, len(v))
            w[:k] = v[:k]
            pred[c] = w
        out[label] = scorer.score_all(pred, ref, args)
    return out


def report(view: str, model: str, scores: dict[str, Any], seconds_per_frame: float) -> None:
    labels = list(scores)
    print(f"\n{view}, MediaPipe {model} ({1 / seconds_per_frame:.1f} frames/s for MediaPipe alone)")
    print(f"  {'channel':16s}" + "".join(f"{lab:>16s}" for lab in labels))
    for c in scores[labels[0]]["channels"]:
        cells = [scores[lab]["channels"].get(c) for lab in labels]
        print(f"  {c:16s}" + "".join(f"{m['MAE']:9.2f} ({m['n']:3d})" if m else f"{'-':>16s}" for m in cells))
    for fam in FAMILIES:
        vals = [np.mean([scores[lab]["channels"][f"{fam}_{s}"]["MAE"] for s in "rl"]) for lab in labels]
        print(f"  {fam + ' (r+l)':16s}" + "".join(f"{v:16.2f}" for v in vals))
    print(f"  {'mean MAE':16s}" + "".join(f"{scores[lab]['mean']['MAE']:16.2f}" for lab in labels))
    print(f"  {'lag (frames)':16s}" + "".join(f"{scores[lab]['lag_frames']:16d}" for lab in labels))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--scorer", type=Path, default=DEFAULT_SCORER)
    ap.add_argument("--models", default="full,heavy", help="comma-separated MediaPipe models")
    ap.add_argument("--no-ensemble", action="store_true", help="skip the full+heavy ensemble's block")
    a = ap.parse_args(argv)
    videos = sorted(a.data.glob("cam*.mp4"))
    if not videos or not a.scorer.is_file():
        print(f"no trial videos in {a.data} or no scorer at {a.scorer}: nothing to measure")
        return 0
    scorer = load_scorer(a.scorer)
    models = a.models.split(",")
    for video in videos:
        runs: dict[str, tuple[np.ndarray, list[Landmarks | None], float]] = {}
        for model in models:
            runs[model] = landmarks(video, model)
        blocks = [(model, *runs[model], False) for model in models]
        if not a.no_ensemble and "full" in runs and "heavy" in runs:
            (t, full, spf_full), (_, heavy, spf_heavy) = runs["full"], runs["heavy"]
            both = [ensemble_landmarks(f, h) for f, h in zip(full, heavy, strict=True)]
            blocks.append(("full+heavy", t, both, spf_full + spf_heavy, True))
        for model, t, marks, spf, offline_only in blocks:
            world = np.stack([np.full((33, 3), np.nan) if m is None else m.world[:, :3] for m in marks])
            with tempfile.TemporaryDirectory() as tmp:
                files, markers = variants(t, marks, Path(tmp), offline_only=offline_only)
                scores = score(scorer, files, world, markers)
            report(video.stem, model, scores, spf)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
