"""The rig's stick-figure checks hold for the body-model fit: the same explicitly posed figures
(``tests/service/stick_figures.py``), seen by a pinhole camera 3 m away, at three headings,
read through the fit's table within 1 degree."""

from __future__ import annotations

import numpy as np
import pytest

from core.bodyfit import BodyFitter, Camera, observation
from core.extractor import extract_batch
from core.filters import FilterSpec
from core.rig.landmark_rig import SEGMENTS
from core.tables import load_table
from tests.service.stick_figures import stick_figure
from tests.service.test_landmark_rig import SINGLE_PLANE

TABLE = load_table("mediapipe_fit")
W, H = 1280, 720
CAMERA = Camera.default(W, H)
# the fit holds the lumbar joint near zero, so a trunk lean is the pelvis's tilt (docs/bodyfit.md)
TRUNK_AS_PELVIS = {"lumbar_extension": "pelvis_tilt"}


def fitted(world: np.ndarray, frames: int = 20) -> tuple[dict[str, float], np.ndarray]:
    """The figure ``world [33, 3]`` (hip-centred, camera axes) placed 3 m in front of the camera,
    fitted for ``frames`` frames (a still pose): the table's angles on the last frame, and the
    fitted root (rig world, metres)."""
    at = world + np.array([0.0, 0.1, 3.0])
    image = CAMERA.f * at[:, :2] / at[:, 2:] + np.array([CAMERA.cx, CAMERA.cy])
    fitter = BodyFitter()
    fits = [fitter.fit(i / 30.0, observation(image, world, np.ones(33), (W, H), camera=CAMERA))
            for i in range(frames)]
    assert fits[-1].valid, fits[-1].reason
    series = extract_batch(TABLE, fits[-1].R[None], np.zeros(1), segments=SEGMENTS,
                           root=fits[-1].root[None], filter=FilterSpec(kind="none"))
    return {c.name: float(series.angles[0, i]) for i, c in enumerate(series.channels)}, fits[-1].root


@pytest.mark.parametrize("heading", [0.0, 90.0, -135.0])
@pytest.mark.parametrize(("pose", "expected"), SINGLE_PLANE)
def test_explicit_stick_figures_are_recovered_by_the_fit(pose: dict[str, float], expected: dict[str, float],
                                                         heading: float) -> None:
    got, _ = fitted(stick_figure(heading, **pose))
    for name, value in expected.items():
        channel = TRUNK_AS_PELVIS.get(name, name)
        assert got[channel] == pytest.approx(value, abs=1.0), (channel, got[channel])
    for channel in ("knee_angle_r", "knee_angle_l", "elbow_flex_r", "elbow_flex_l"):
        key = {"knee_angle": "knee_flex", "elbow_flex": "elbow_flex"}[channel[:-2]] + channel[-2:]
        if key not in pose:
            assert got[channel] == pytest.approx(0.0, abs=1.0), channel


def test_neutral_standing_reads_zero_and_the_root_is_where_the_figure_stands() -> None:
    got, root = fitted(stick_figure(37.0))
    # the hip centre, 3 m in front of the camera and 0.1 m below its axis, in rig-world axes
    # (X toward the camera, Y up, Z toward the image's left)
    np.testing.assert_allclose(root, [-3.0, -0.1, 0.0], atol=0.02)
    for name in ("hip_flexion_r", "hip_flexion_l", "knee_angle_r", "knee_angle_l", "ankle_angle_r",
                 "ankle_angle_l", "elbow_flex_r", "elbow_flex_l", "pelvis_tilt", "pelvis_list"):
        assert got[name] == pytest.approx(0.0, abs=1.0), name
