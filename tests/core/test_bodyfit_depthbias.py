"""MediaPipe's held depth bias per limb bone (``core.bodyfit.depthbias``), on the synthetic takes of
``test_bodyfit`` (their world landmarks carry a 10 cm depth bias per bone held for 2 s)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from core.bodyfit import FitSettings, fit_sequence, observation
from core.bodyfit.depthbias import (
    ARMS,
    LIMB_BONES,
    BiasSettings,
    arm_lengths,
    corrected,
    depth_bias,
    joint_estimate,
)
from core.bodyfit.kinematics import Kinematics, rotvec_to_matrix
from core.bodyfit.skeleton import CAM_FROM_REST, MARKERS, estimate_shape
from tests.core import test_bodyfit as scenes

_M = {lm: i for i, (lm, _, _) in enumerate(MARKERS)}


def _true_markers(motion: str, view_deg: float) -> np.ndarray:
    """The synthetic take's noiseless skeleton markers ``[T, M, 3]`` (as ``scenes.scene`` poses them)."""
    kin = Kinematics(scenes.TRUE_SHAPE)
    heading = rotvec_to_matrix(np.array([0.0, math.radians(view_deg), 0.0]))
    out = []
    for i in range(int(scenes.FPS * scenes.SECONDS)):
        q, tilt, travel = scenes.MOTIONS[motion]((i / scenes.FPS) % 2.0 / 2.0)
        R_root = heading @ CAM_FROM_REST @ rotvec_to_matrix(np.array([0.0, 0.0, -math.radians(tilt)]))
        t_root = np.array([0.0, 0.1, 3.0]) + travel * R_root[:, 0] * np.array([1.0, 0.0, 1.0])
        out.append(kin.pose(R_root, t_root, q).markers)
    return np.array(out)


def _unit_z(P: np.ndarray, a: int, b: int) -> np.ndarray:
    v = P[:, b] - P[:, a]
    return np.asarray(v[:, 2] / np.linalg.norm(v, axis=1))


@pytest.mark.parametrize("method", ["geometric", "joint"])
def test_the_estimated_bias_brings_the_shanks_depth_nearer_the_truth(method: str) -> None:
    images, worlds, _, t = scenes.scene(scenes.squat, 30.0, seed=100)
    vis = scenes._visibility()
    obs = [observation(img, wld, vis, (scenes.W, scenes.H)) for img, wld in zip(images, worlds, strict=True)]
    fits = fit_sequence(t, obs, bias=None)
    body = estimate_shape(worlds, np.tile(vis, (len(t), 1)))
    assert body is not None
    est = depth_bias(t, obs, [f.pose for f in fits], Kinematics(body), settings=FitSettings(),
                     bias=BiasSettings(method=method))
    truth = _true_markers("squat", 30.0)
    for j in (1, 5):  # the shanks
        a, b = LIMB_BONES[j]
        true_z = _unit_z(truth, _M[a], _M[b])
        mp_z = _unit_z(worlds, a, b)
        ok = np.isfinite(est[:, j])
        assert ok.mean() > 0.5, f"bone {a}-{b}: an estimate in only {ok.mean():.0%} of the frames"
        before = float(np.mean(np.abs(mp_z[ok] - true_z[ok])))
        after = float(np.mean(np.abs(mp_z[ok] - est[ok, j] - true_z[ok])))
        assert after < 0.8 * before, f"bone {a}-{b}: unit-z error {before:.3f} -> {after:.3f}"


def test_a_correction_moves_only_its_bone_and_keeps_every_length() -> None:
    images, worlds, _, _ = scenes.scene(scenes.walk, 60.0, seed=3)
    obs = observation(images[10], worlds[10], scenes._visibility(), (scenes.W, scenes.H))
    same = corrected(obs, np.full(len(LIMB_BONES), np.nan))
    np.testing.assert_allclose(same.world, obs.world, atol=1e-12)
    bias = np.full(len(LIMB_BONES), np.nan)
    bias[1] = 0.2  # the right shank
    moved = corrected(obs, bias)
    for j, (a, b) in enumerate(LIMB_BONES):
        d0, d1 = obs.world[b] - obs.world[a], moved.world[b] - moved.world[a]
        assert np.linalg.norm(d1) == pytest.approx(np.linalg.norm(d0), rel=1e-9)
        u0, u1 = d0 / np.linalg.norm(d0), d1 / np.linalg.norm(d1)
        if j == 1:
            assert u1[2] == pytest.approx(u0[2] - 0.2, abs=1e-9)
            assert math.atan2(u1[1], u1[0]) == pytest.approx(math.atan2(u0[1], u0[0]), abs=1e-9)
        else:
            np.testing.assert_allclose(u1, u0, atol=1e-9)


def test_the_offline_fit_with_the_correction_fits_every_frame_and_is_no_worse() -> None:
    images, worlds, truth, t = scenes.scene(scenes.squat, 30.0, seed=101)
    vis = scenes._visibility()
    obs = [observation(img, wld, vis, (scenes.W, scenes.H)) for img, wld in zip(images, worlds, strict=True)]
    errs = []
    for bias in (None, BiasSettings()):
        fits = fit_sequence(t, obs, bias=bias)
        assert all(f.valid for f in fits)
        got = scenes._angles_through_table(np.stack([f.R for f in fits]), np.stack([f.root for f in fits]), t)
        errs.append(float(np.mean(np.abs(got - truth)[:, scenes.LEGS])))
    assert errs[1] <= errs[0] + 0.5, f"knee/hip MAE {errs[0]:.2f} without the correction, {errs[1]:.2f} with"


#: The arms' route (offline, opt-in): the bias of each arm bone and the arms' lengths from the image
#: together, two rounds; with the tight image term (2 px noise in these takes, 0.1 % of 1920 px).
ARM_ROUTE = BiasSettings(method="joint", bones=ARMS, arm_lengths=True, rounds=2)
TIGHT = FitSettings(sigma_image=0.001)


@pytest.mark.parametrize(("motion", "view_deg", "seed"), [("squat", 30.0, 100), ("walk", 60.0, 101)])
def test_the_upper_arm_length_from_the_image_is_nearer_the_truth_than_the_world_landmarks(
        motion: str, view_deg: float, seed: int) -> None:
    """A held depth bias lengthens a bone measured from the world landmarks (its depth error adds
    in quadrature); the joint estimate's length fits the image extent at the fitted depth."""
    images, worlds, _, t = scenes.scene(scenes.MOTIONS[motion], view_deg, seed=seed)
    vis = scenes._visibility()
    obs = [observation(img, wld, vis, (scenes.W, scenes.H)) for img, wld in zip(images, worlds, strict=True)]
    body = estimate_shape(worlds, np.tile(vis, (len(t), 1)))
    assert body is not None
    fits = fit_sequence(t, obs, settings=TIGHT, shape=body)
    _, length = joint_estimate(t, obs, [f.pose for f in fits], Kinematics(body), settings=TIGHT,
                               bias=BiasSettings(method="joint", bones=ARMS))
    upper, fore = arm_lengths(length)
    assert upper is not None and fore is not None
    true = scenes.TRUE_SHAPE.upper_arm
    assert abs(upper - true) < 0.5 * abs(body.upper_arm - true), (
        f"upper arm {upper:.3f} m from the image, {body.upper_arm:.3f} from the world landmarks, true {true}")
    assert abs(fore - scenes.TRUE_SHAPE.forearm) < 0.05, f"forearm {fore:.3f} m from the image"


def test_the_arms_route_brings_the_offline_elbows_nearer_the_truth() -> None:
    images, worlds, truth, t = scenes.scene(scenes.squat, 60.0, seed=100)
    vis = scenes._visibility()
    obs = [observation(img, wld, vis, (scenes.W, scenes.H)) for img, wld in zip(images, worlds, strict=True)]
    errs = []
    for bias in (None, ARM_ROUTE):
        fits = fit_sequence(t, obs, settings=TIGHT, bias=bias)
        assert all(f.valid for f in fits)
        got = scenes._angles_through_table(np.stack([f.R for f in fits]), np.stack([f.root for f in fits]), t)
        errs.append(np.mean(np.abs(got - truth)[int(2 * scenes.FPS):], axis=0))
    before, after = errs
    report = f"elbow MAE r/l {before[scenes.ARMS].round(1)} without, {after[scenes.ARMS].round(1)} with"
    assert (after[scenes.ARMS] <= 5.0).all(), report
    assert after[scenes.ARMS].mean() < before[scenes.ARMS].mean(), report
    legs = f"knee/hip MAE {before[scenes.LEGS].round(1)} without, {after[scenes.LEGS].round(1)} with"
    assert after[scenes.LEGS].mean() <= before[scenes.LEGS].mean() + 0.5, legs
