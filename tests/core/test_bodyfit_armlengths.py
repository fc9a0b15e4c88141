"""The arms' lengths from the image (``core.bodyfit.armlengths``), the live fit's.

A known arm is moved in front of a pinhole camera at known depths and its image landmarks get
2 px noise; the estimator is fed each frame's image extents at the true depths (what the fit's
markers give it) and must read the bones' lengths from them, and a bone that never comes into
the image plane must not be read longer than it is.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from core.bodyfit import BodyFitter, estimate_shape, observation
from core.bodyfit.armlengths import ArmLengths, ArmLengthSettings, image_extent
from core.bodyfit.skeleton import MARKERS
from tests.core.test_bodyfit import TRUE_SHAPE, H, W, _visibility, scene, walk

F, CX, CY, FPS = 1728.0, 540.0, 960.0, 30.0
UPPER, FORE = 0.30, 0.26
_M = {lm: i for i, (lm, _, _) in enumerate(MARKERS)}
#: (shoulder, elbow, wrist) landmarks of the right and left arms
_SIDES = ((12, 14, 16), (11, 13, 15))


def _direction(theta: float, plane_deg: float) -> np.ndarray:
    """A unit vector swung ``theta`` (rad) from straight down in a vertical plane at
    ``plane_deg`` to the image plane (0: the bone stays in the image plane)."""
    a = math.radians(plane_deg)
    across = np.array([math.cos(a), 0.0, math.sin(a)])
    return math.sin(theta) * across + math.cos(theta) * np.array([0.0, 1.0, 0.0])


def _frames(swing: tuple[float, float], plane_deg: float, seconds: float = 10.0, seed: int = 0
            ) -> tuple[list[tuple[np.ndarray, np.ndarray]], float, float]:
    """Image landmarks (2 px noise) and true markers per frame of both arms swinging between
    ``swing`` (deg from straight down; the forearm 20 deg further) at 2.5-3.5 m, and the upper
    arm's and forearm's largest true extent across the optical axis."""
    rng = np.random.default_rng(seed)
    out, most_u, most_f = [], 0.0, 0.0
    for i in range(int(seconds * FPS)):
        t = i / FPS
        lo, hi = (math.radians(v) for v in swing)
        theta = lo + (hi - lo) * (0.5 - 0.5 * math.cos(2 * math.pi * t / 2.0))
        depth = 3.0 + 0.5 * math.sin(2 * math.pi * t / 7.0)
        markers = np.zeros((len(MARKERS), 3))
        markers[:, 2] = depth
        image = np.full((33, 2), np.nan)
        for k, (s, e, w) in enumerate(_SIDES):
            shoulder = np.array([0.2 * (1 - 2 * k), -0.3, depth])
            u1, u2 = _direction(theta, plane_deg), _direction(theta + math.radians(20.0), plane_deg)
            elbow, wrist = shoulder + UPPER * u1, shoulder + UPPER * u1 + FORE * u2
            most_u = max(most_u, UPPER * math.hypot(u1[0], u1[1]))
            most_f = max(most_f, FORE * math.hypot(u2[0], u2[1]))
            for lm, p in ((s, shoulder), (e, elbow), (w, wrist)):
                markers[_M[lm]] = p
                image[lm] = [F * p[0] / p[2] + CX, F * p[1] / p[2] + CY]
        out.append((image + rng.normal(0.0, 2.0, image.shape), markers))
    return out, most_u, most_f


def _estimate(frames: list[tuple[np.ndarray, np.ndarray]], settings: ArmLengthSettings | None = None
              ) -> tuple[float | None, float | None]:
    arms, vis = ArmLengths(settings), np.ones(33)
    for image, markers in frames:
        arms.add(image_extent(image, vis, markers, F, 0.5))
    return arms.lengths()


def test_a_known_arm_crossing_the_image_plane_is_read_at_its_length() -> None:
    frames, _, _ = _frames((-30.0, 40.0), plane_deg=45.0)  # both bones through the plane
    upper, fore = _estimate(frames)
    assert upper is not None and fore is not None
    assert upper == pytest.approx(UPPER, rel=0.025) and fore == pytest.approx(FORE, rel=0.025)
    assert upper < UPPER * 1.005 and fore < FORE * 1.005  # if anything short (the milder error)


def test_the_noise_correction_takes_the_quantiles_excess_off() -> None:
    frames, _, _ = _frames((-5.0, 5.0), plane_deg=0.0)  # always in the image plane
    raw, _ = _estimate(frames, ArmLengthSettings(noise_gain=0.0))
    upper, _ = _estimate(frames)
    assert raw is not None and upper is not None
    assert raw > UPPER * 1.01, raw  # the 90 % quantile of 2 px noise at 3 m: about 2 % long
    assert abs(upper - UPPER) < abs(raw - UPPER) and upper == pytest.approx(UPPER, rel=0.01)


def test_a_bone_never_leaving_foreshortening_is_not_read_long() -> None:
    frames, most_u, most_f = _frames((40.0, 80.0), plane_deg=90.0)  # at least 40 deg out of the plane
    upper, fore = _estimate(frames)
    assert upper is not None and fore is not None
    assert most_u < 0.8 * UPPER and most_f < 0.8 * FORE  # the scene does what it says
    assert upper <= most_u * 1.02 and fore <= most_f * 1.02, (upper, most_u, fore, most_f)


def test_too_few_samples_give_no_length_and_the_world_one_is_kept() -> None:
    frames, _, _ = _frames((-10.0, 60.0), plane_deg=45.0, seconds=0.5)  # 15 frames, 30 samples a bone
    arms, vis = ArmLengths(ArmLengthSettings(min_samples=60)), np.ones(33)
    for image, markers in frames:
        arms.add(image_extent(image, vis, markers, F, 0.5))
    assert arms.lengths() == (None, None)
    assert arms.blended(0.33, 0.28) == (0.33, 0.28)
    hidden = np.ones(33)
    hidden[[13, 14]] = 0.0  # both elbows not visible: no upper arm or forearm sample
    assert np.isnan(image_extent(frames[0][0], hidden, frames[0][1], F, 0.5)).all()


def test_the_image_length_is_kept_within_its_bounds_of_the_world_one() -> None:
    frames, _, _ = _frames((-10.0, 60.0), plane_deg=45.0)
    arms, vis = ArmLengths(ArmLengthSettings(bounds=(0.9, 1.1))), np.ones(33)
    for image, markers in frames:
        arms.add(image_extent(image, vis, markers, F, 0.5))
    upper, fore = arms.blended(0.20, 0.40)  # the image's 0.30 / 0.26 far outside both
    assert upper == pytest.approx(0.22) and fore == pytest.approx(0.36)


def test_the_live_fit_learns_the_arms_nearer_their_length_than_the_world_landmarks() -> None:
    images, worlds, _, t = scene(walk, 30.0, seed=3)
    fitter, vis = BodyFitter(arm_lengths=ArmLengthSettings()), _visibility()
    for ti, img, wld in zip(t, images, worlds, strict=True):
        fitter.fit(float(ti), observation(img, wld, vis, (W, H)))
    world = estimate_shape(worlds, np.tile(vis, (len(worlds), 1)))
    assert fitter.shape is not None and world is not None
    # the upper arm's world length carries the held depth bias of both its ends (the forearm's
    # ends share one): the image's is nearer the truth
    upper = TRUE_SHAPE.upper_arm
    assert abs(fitter.shape.upper_arm - upper) < 0.5 * abs(world.upper_arm - upper), (fitter.shape, world)
    assert fitter.shape.forearm == pytest.approx(TRUE_SHAPE.forearm, rel=0.05)
