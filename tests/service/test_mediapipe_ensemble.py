"""Two MediaPipe models, one fit (``mediapipe:full+heavy``, offline): the spec, how a frame's
landmarks are combined, and a short real run on the bundled clip."""

from __future__ import annotations

import numpy as np
import pytest

from service.capture.estimators import (
    DEFAULT_ESTIMATOR,
    OFFLINE_ESTIMATOR,
    EstimatorError,
    create_estimator,
    default_estimator,
)
from service.capture.estimators.mediapipe import Landmarks
from service.capture.estimators.mediapipe_ensemble import OFFLINE_ONLY, ensemble_landmarks
from service.capture.estimators.mediapipe_fit import MediaPipeFitEstimator
from service.capture.worker import DEMO_CLIP
from service.cli.process import estimate_file, process_file
from service.estimator_spec import EstimatorSpecError, parse_mediapipe_spec
from service.frames import ImageFrame
from tests.service.test_mediapipe_models import require_model

# -- the spec ---------------------------------------------------------------------------------

@pytest.mark.parametrize(("arg", "models"), [
    ("full+heavy", ("full", "heavy")),
    ("heavy+full", ("heavy", "full")),
    ("lite+full:focal=1.2", ("lite", "full")),
    ("full+heavy:fit", ("full", "heavy")),
    ("heavy", ("heavy",)),
    ("", ("full",)),
])
def test_the_spec_names_one_or_two_models(arg: str, models: tuple[str, ...]) -> None:
    spec = parse_mediapipe_spec(arg)
    assert spec.models == models
    assert not spec.rig


@pytest.mark.parametrize("arg", ["full+full", "full+heavy+lite", "full+huge", "+heavy", "full+",
                                 "full:heavy"])
def test_the_spec_rejects_other_model_lists(arg: str) -> None:
    with pytest.raises(EstimatorSpecError, match=r"mediapipe:full\+heavy"):
        parse_mediapipe_spec(arg)


def test_two_models_are_for_the_fit_not_the_rig() -> None:
    with pytest.raises(EstimatorSpecError, match="not read by the rig"):
        parse_mediapipe_spec("full+heavy:rig")
    with pytest.raises(EstimatorError, match="not read by the rig"):
        create_estimator("mediapipe:full+heavy:rig")


# -- one frame's combination ------------------------------------------------------------------

def landmarks(seed: int, size: tuple[int, int] = (640, 360)) -> Landmarks:
    rng = np.random.default_rng(seed)
    vis = rng.uniform(0.2, 1.0, 33)
    return Landmarks(world=np.column_stack([rng.normal(0, 0.3, (33, 3)), vis]),
                     image=np.column_stack([rng.uniform(0, 360, (33, 2)), vis]), image_size=size)


def test_the_image_landmarks_are_averaged_the_world_landmarks_are_the_first_models() -> None:
    a, b = landmarks(1), landmarks(2)
    both = ensemble_landmarks(a, b)
    assert both is not None and both.image_size == a.image_size
    np.testing.assert_allclose(both.image[:, :2], (a.image[:, :2] + b.image[:, :2]) / 2)
    np.testing.assert_array_equal(both.world[:, :3], a.world[:, :3])
    vis = (a.world[:, 3] + b.world[:, 3]) / 2
    np.testing.assert_allclose(both.world[:, 3], vis)
    np.testing.assert_allclose(both.image[:, 2], vis)
    swapped = ensemble_landmarks(b, a)
    assert swapped is not None
    np.testing.assert_allclose(swapped.image, both.image)
    np.testing.assert_array_equal(swapped.world[:, :3], b.world[:, :3])


def test_a_frame_one_model_missed_keeps_the_others_landmarks() -> None:
    a = landmarks(3)
    assert ensemble_landmarks(a, None) is a
    assert ensemble_landmarks(None, a) is a
    assert ensemble_landmarks(None, None) is None


def test_landmarks_of_different_images_are_refused() -> None:
    with pytest.raises(ValueError, match="different images"):
        ensemble_landmarks(landmarks(4), landmarks(5, size=(1280, 720)))


# -- a real run -------------------------------------------------------------------------------

FRAMES = 30  # the woman enters at about frame 10 (tests/service/test_mediapipe_clip.py)


def test_service_process_fits_both_models_on_the_demo_clip() -> None:
    require_model("heavy")
    ensemble = create_estimator("mediapipe:full+heavy")
    try:
        assert isinstance(ensemble, MediaPipeFitEstimator), "service process fits it offline"
        assert ensemble.info.estimator == "mediapipe-fit-full+heavy"
        assert ensemble.model_name == "pose_landmark_full+pose_landmark_heavy"
        result = process_file(DEMO_CLIP, ensemble, max_frames=FRAMES)
        assert ensemble.landmarker.last_model_s is not None and ensemble.landmarker.last_model_s > 0
    finally:
        ensemble.close()
    full = create_estimator("mediapipe")
    try:
        alone = process_file(DEMO_CLIP, full, max_frames=FRAMES)
    finally:
        full.close()
    assert result.frames == alone.frames == FRAMES
    assert "full+heavy" in result.recording.source
    assert result.valid >= 0.6 * FRAMES and result.valid >= alone.valid - 2
    kp, kp_full = result.recording.keypoints, alone.recording.keypoints
    assert kp is not None and kp_full is not None
    both = np.isfinite(kp[..., 0]).all(axis=1) & np.isfinite(kp_full[..., 0]).all(axis=1)
    assert both.sum() >= 0.6 * FRAMES
    gap = np.linalg.norm(kp[both, :, :2] - kp_full[both, :, :2], axis=-1)
    # Half of heavy's landmarks went in: near full's (the same person), never the same.
    assert 0.05 < float(np.median(gap)) < 10.0, f"median gap to full alone {np.median(gap):.2f} px"
    assert np.isfinite(result.series.angles[both]).any(axis=0).sum() >= 8, "angles came out"


def test_the_live_path_reports_every_frame_offline_only() -> None:
    require_model("heavy")
    ensemble = create_estimator("mediapipe:full+heavy")
    image = ImageFrame(image=np.zeros((360, 640, 3), dtype=np.uint8), t=0.0, index=0)
    try:
        frames = [ensemble.estimate(image) for _ in range(3)]  # as the live worker calls it
        with pytest.raises(ValueError, match="offline only"):  # and a whole file, live, is refused
            estimate_file(DEMO_CLIP, ensemble, max_frames=3, mode="live")
    finally:
        ensemble.close()
    assert all(not f.valid and f.reason == OFFLINE_ONLY for f in frames)


def test_service_process_uses_the_ensemble_offline_and_the_live_default_live() -> None:
    assert default_estimator("offline") == OFFLINE_ESTIMATOR == "mediapipe:full+heavy"
    assert default_estimator("live") == DEFAULT_ESTIMATOR
