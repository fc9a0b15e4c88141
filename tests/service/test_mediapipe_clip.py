"""MediaPipe Pose + the landmark rig or the body-model fit + the extractor on the bundled clip of
a real person walking.

The clip (service/assets/demo_walk.md): a woman walks to the right (frames ~10-85), turns, and
walks back (~95-150); a man stands on a box in the background. MediaPipe's side-view depth is
poor, so these checks are about the *shape* of the knee curves, not their values.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.signal import find_peaks

from core.io.motfile import read_mot
from core.io.recording import load_recording
from service.capture.estimators.mediapipe import MediaPipePoseEstimator
from service.capture.estimators.mediapipe_fit import MediaPipeFitEstimator
from service.capture.worker import DEMO_CLIP
from service.cli.process import ProcessResult, process_file

ROOT = Path(__file__).resolve().parents[2]
WALK = slice(10, 150)
FPS = 30.0


@pytest.fixture(scope="module", params=["rig", "fit offline", "fit live"])
def result(request: pytest.FixtureRequest) -> ProcessResult:
    """The whole clip through the rig, the offline fit (the `service process` default) and the
    causal fit."""
    if request.param == "rig":
        with MediaPipePoseEstimator() as estimator:
            return process_file(DEMO_CLIP, estimator)
    with MediaPipeFitEstimator() as fit:
        return process_file(DEMO_CLIP, fit, mode=request.param.split()[1])


def channel(result: ProcessResult, name: str) -> np.ndarray:
    names = [c.name for c in result.series.channels]
    return result.series.angles[:, names.index(name)]


def test_a_person_is_found_in_most_frames(result: ProcessResult) -> None:
    assert result.frames == 161
    assert result.valid >= 0.85 * result.frames
    kp = result.recording.keypoints
    assert kp is not None
    ok = np.isfinite(kp[:, :, 0]).all(axis=1)
    assert ok.sum() == result.valid
    assert np.all((kp[ok, :, 0] > -50) & (kp[ok, :, 0] < 690)), "keypoints in image pixels (640 wide)"
    assert not result.table.is_clinical, "geometric table: never clinical"


@pytest.mark.parametrize("side", ["r", "l"])
def test_knee_flexion_rises_and_falls_like_gait(result: ProcessResult, side: str) -> None:
    knee = channel(result, f"knee_angle_{side}")[WALK]
    assert np.isfinite(knee).mean() > 0.9
    filled = np.nan_to_num(knee, nan=float(np.nanmedian(knee)))
    peaks, _ = find_peaks(filled, prominence=15.0, distance=10)
    troughs, _ = find_peaks(-filled, prominence=15.0, distance=10)
    assert len(peaks) >= 3 and len(troughs) >= 2, "repeated flexion and extension, not a constant"
    intervals = np.diff(peaks) / FPS
    assert np.all((intervals > 0.3) & (intervals < 1.6)), f"a walking rhythm, got {intervals} s"
    assert 30.0 < np.median(filled[peaks]) < 90.0, "swing-phase flexion"
    assert np.median(filled[troughs]) < 25.0, "near-extension in stance"


def test_the_command_line_writes_angles_and_a_re_extractable_recording(tmp_path: Path) -> None:
    mot, raw, csv = tmp_path / "walk.mot", tmp_path / "walk_raw.npz", tmp_path / "again.csv"
    run = subprocess.run([sys.executable, "-m", "service", "process", str(DEMO_CLIP), "--out", str(mot),
                          "--keypoints", str(raw), "--max-frames", "40"],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert "NOT VALIDATED" in run.stdout and "frames/s" in run.stdout
    table = read_mot(mot)
    assert len(table.time) == 40 and "knee_angle_r" in table.labels
    rec = load_recording(raw)
    assert rec.table == "mediapipe_fit"
    assert "full+heavy" in (rec.source or ""), rec.source  # offline's default: both models, one fit
    assert rec.keypoints is not None and rec.keypoints.shape == (40, 33, 3)
    again = subprocess.run([sys.executable, "-m", "core.extract", str(raw), "--out", str(csv), "--quiet"],
                           cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert again.returncode == 0, again.stderr
    lines = csv.read_text().splitlines()
    assert tuple(lines[0].split(",")[1:]) == table.labels and len(lines) == 41
    re_read = np.genfromtxt(csv, delimiter=",", skip_header=1)[:, 1:]
    np.testing.assert_allclose(re_read, table.data, atol=1e-2)  # float32 recording, print precision


def test_the_command_line_names_a_bad_input(tmp_path: Path) -> None:
    run = subprocess.run([sys.executable, "-m", "service", "process", str(tmp_path / "nope.mp4"),
                          "--out", str(tmp_path / "x.mot")], cwd=ROOT, capture_output=True, text=True,
                         timeout=60)
    assert run.returncode == 2 and "nope.mp4: no such video file" in run.stderr
    run = subprocess.run([sys.executable, "-m", "service", "process", str(DEMO_CLIP),
                          "--out", str(tmp_path / "x.txt")], cwd=ROOT, capture_output=True, text=True,
                         timeout=60)
    assert run.returncode == 2 and "expected a .mot or .csv" in run.stderr


def test_an_unknown_processing_mode_is_refused() -> None:
    with MediaPipeFitEstimator() as fit, pytest.raises(ValueError, match="mode: expected one of"):
        process_file(DEMO_CLIP, fit, mode="batch")
