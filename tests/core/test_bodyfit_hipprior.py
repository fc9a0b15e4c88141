"""The hips' pose prior (``FitSettings.sigma_hip_adduction_deg``, ``sigma_hip_rotation_deg``).

The image fixes a thigh's direction only up to its depth, and people flex the hip far more than
they abduct it, so the fit holds hip adduction weakly toward zero (docs/bodyfit.md). These
tests check the term itself against its definition, and that a real abduction is still read:
a side leg raise to 30 degrees, in the synthetic scenes of ``test_bodyfit`` (same camera, image
noise and depth biases).
"""

from __future__ import annotations

import dataclasses
import math
from functools import cache

import numpy as np
import pytest

from core.bodyfit import BodyFitter, observation
from core.bodyfit.kinematics import Kinematics
from core.bodyfit.skeleton import CAM_FROM_REST, DOFS, SEGMENTS
from core.bodyfit.solver import FitSettings, Observation, Pose, terms
from core.extractor import extract_batch
from core.filters import FilterSpec
from core.tables import load_table
from tests.core.test_bodyfit import (
    _CH,
    FPS,
    SEEDS,
    TRUE_SHAPE,
    H,
    W,
    _q,
    _visibility,
    scene,
)

ADD = [k for k, d in enumerate(DOFS) if d.channel.startswith("hip_adduction")]
ROT = [k for k, d in enumerate(DOFS) if d.channel.startswith("hip_rotation")]
READ = ("hip_adduction_r", "hip_adduction_l", "hip_flexion_r", "hip_flexion_l")


def side_raise(phase: float) -> tuple[np.ndarray, float, float]:
    """Each leg in turn abducted to 30 degrees (a little flexed), the other standing."""
    s = math.sin(2 * math.pi * phase)
    ar, al = max(0.0, s), max(0.0, -s)
    q = _q(hip_adduction_r=-30 * ar, hip_adduction_l=-30 * al, hip_flexion_r=10 * ar, hip_flexion_l=10 * al,
           knee_angle_r=5 + 10 * ar, knee_angle_l=5 + 10 * al, arm_flex_r=20 * s, arm_flex_l=-20 * s,
           elbow_flex_r=30, elbow_flex_l=30)
    return q, 5.0, 0.0


def _frame() -> tuple[Kinematics, Pose, Observation]:
    images, worlds, _, _ = scene(side_raise, 30.0, seed=SEEDS[0])
    obs = observation(images[15], worlds[15], _visibility(), (W, H))
    q = np.random.default_rng(4).normal(0.0, 0.3, len(DOFS))
    pose = Pose(R_root=CAM_FROM_REST.copy(), t_root=np.array([0.0, 0.1, 3.0]), q=q)
    return Kinematics(TRUE_SHAPE), pose, obs


def test_the_prior_adds_each_hip_angle_over_its_sigma_squared_to_the_cost_and_its_derivatives() -> None:
    kin, pose, obs = _frame()
    posed = kin.pose(pose.R_root, pose.t_root, pose.q)
    base = FitSettings()
    without = dataclasses.replace(base, sigma_hip_adduction_deg=None, sigma_hip_rotation_deg=None)
    with_ = dataclasses.replace(base, sigma_hip_adduction_deg=20.0, sigma_hip_rotation_deg=35.0)
    c0, g0, H0 = terms(obs, settings=without).evaluate(posed, pose)
    c1, g1, H1 = terms(obs, settings=with_).evaluate(posed, pose)
    inv = np.zeros(len(DOFS))
    inv[ADD], inv[ROT] = 1.0 / math.radians(20.0), 1.0 / math.radians(35.0)
    assert c1 - c0 == pytest.approx(float(np.sum((pose.q * inv) ** 2)), rel=1e-9)
    np.testing.assert_allclose(g1[6:] - g0[6:], pose.q * inv**2, atol=1e-9)
    np.testing.assert_allclose(g1[:6], g0[:6], atol=1e-12)
    np.testing.assert_allclose(H1 - H0, np.diag(np.concatenate([np.zeros(6), inv**2])), atol=1e-9)


def test_the_prior_is_zero_at_zero_abduction_and_rotation() -> None:
    kin, pose, obs = _frame()
    q = pose.q.copy()
    q[ADD + ROT] = 0.0
    pose = dataclasses.replace(pose, q=q)
    posed = kin.pose(pose.R_root, pose.t_root, pose.q)
    on = FitSettings(sigma_hip_adduction_deg=20.0, sigma_hip_rotation_deg=20.0)
    off = FitSettings(sigma_hip_adduction_deg=None, sigma_hip_rotation_deg=None)
    a = terms(obs, settings=on).evaluate(posed, pose, jacobian=False)[0]
    b = terms(obs, settings=off).evaluate(posed, pose, jacobian=False)[0]
    assert a == pytest.approx(b, rel=1e-12)


@cache
def _side_raise_errors(view_deg: float, seed: int, sigma: float | None) -> np.ndarray:
    """MAE (deg) of ``READ`` of the live fit of a side raise, after its first two seconds."""
    images, worlds, _, t = scene(side_raise, view_deg, seed=seed)
    settings = FitSettings(sigma_hip_adduction_deg=sigma)
    fitter, vis = BodyFitter(settings), _visibility()
    fits = [fitter.fit(float(ti), observation(img, wld, vis, (W, H)))
            for ti, img, wld in zip(t, images, worlds, strict=True)]
    assert all(f.valid for f in fits[1:]), [f.reason for f in fits if not f.valid][:3]
    series = extract_batch(load_table("mediapipe_fit"), np.stack([f.R for f in fits]), t, segments=SEGMENTS,
                           root=np.stack([f.root for f in fits]), filter=FilterSpec(kind="none"))
    names = [c.name for c in series.channels]
    got = series.angles[:, [names.index(c) for c in READ]]
    truth = np.array([[math.degrees(q[_CH.index(c)]) * DOFS[_CH.index(c)].sign for c in READ]
                      for q in (side_raise((ti % 2.0) / 2.0)[0] for ti in t)])
    skip = int(2 * FPS)
    return np.asarray(np.nanmean(np.abs(got[skip:] - truth[skip:]), axis=0))


@pytest.mark.parametrize("view_deg", [30.0, 60.0])
def test_a_real_side_raise_to_30_degrees_is_still_read_with_the_prior(view_deg: float) -> None:
    seeds = SEEDS[:2]
    on = np.mean([_side_raise_errors(view_deg, s, 20.0) for s in seeds], axis=0)
    off = np.mean([_side_raise_errors(view_deg, s, None) for s in seeds], axis=0)
    report = {c: (round(float(a), 2), round(float(b), 2)) for c, a, b in zip(READ, on, off, strict=True)}
    assert (on <= 5.0).all(), f"hip MAE above 5 deg with the prior (with, without): {report}"
    assert (on <= off + 0.5).all(), f"the prior costs the side raise over 0.5 deg (with, without): {report}"
