"""The fit's hip landmarks: carried by the thighs, ``hip_drop`` below the hip joint centres.

MediaPipe's hip landmark is not the joint centre; the skeleton carries it on the femur and
sizes the drop per person from the trunk-to-leg proportion (``core.bodyfit.skeleton.hip_drop``).
These tests check the rule, its recovery from world landmarks, and the Jacobian with a drop.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from core.bodyfit import BodyShape
from core.bodyfit.kinematics import Kinematics, rotvec_to_matrix
from core.bodyfit.skeleton import CAM_FROM_REST, DOFS, MARKERS, TRUNK_TO_LEG, estimate_shape, hip_drop
from tests.core.fit_checks import assert_jacobian_matches_finite_differences

SHAPE = BodyShape(hip_width=0.20, trunk=0.50, shoulder_width=0.36, thigh=0.45, shank=0.42,
                  heel_back=0.05, heel_down=0.07, foot=0.22, upper_arm=0.30, forearm=0.27)


def _world(shape: BodyShape, frames: int = 30) -> tuple[np.ndarray, np.ndarray]:
    """World landmarks ``[T, 33, 3]`` (hip-centred) and visibility of a body swaying its hips."""
    kin = Kinematics(shape)
    world = np.full((frames, 33, 3), np.nan)
    vis = np.zeros((frames, 33))
    flex = [k for k, d in enumerate(DOFS) if d.channel.startswith("hip_flexion")]
    for i in range(frames):
        q = np.zeros(len(DOFS))
        q[flex] = np.radians(40.0 * np.sin(2 * np.pi * i / frames))
        X = kin.pose(CAM_FROM_REST, np.array([0.0, 0.0, 3.0]), q).markers
        hips = X[[m for m, (lm, _, _) in enumerate(MARKERS) if lm in (23, 24)]].mean(axis=0)
        for m, (lm, _, _) in enumerate(MARKERS):
            world[i, lm] = X[m] - hips
            vis[i, lm] = 1.0
    return world, vis


def test_a_body_in_standard_proportions_has_no_drop_and_a_long_trunk_gives_it_back() -> None:
    trunk = TRUNK_TO_LEG * (0.45 + 0.42)
    assert hip_drop(trunk, 0.45, 0.42) == pytest.approx(0.0, abs=1e-12)
    assert hip_drop(trunk - 0.05, 0.45, 0.42) == 0.0  # a short trunk is not a negative drop
    # landmarks 4 cm down straight thighs: the trunk reads 4 cm long, the thigh 4 cm short
    assert hip_drop(trunk + 0.04, 0.45 - 0.04, 0.42) == pytest.approx(0.04, abs=1e-9)
    assert hip_drop(trunk + 0.5, 0.45, 0.42) == pytest.approx(0.2 * 0.45)  # clipped


def test_the_drop_and_the_joint_lengths_are_recovered_from_world_landmarks() -> None:
    true = dataclasses.replace(SHAPE, trunk=TRUNK_TO_LEG * (SHAPE.thigh + SHAPE.shank), hip_drop=0.05)
    world, vis = _world(true)
    got = estimate_shape(world, vis)
    assert got is not None
    assert got.hip_drop == pytest.approx(0.05, abs=0.01)
    assert got.thigh == pytest.approx(true.thigh, abs=0.015)
    assert got.trunk == pytest.approx(true.trunk, abs=0.02)
    level = estimate_shape(*_world(dataclasses.replace(true, hip_drop=0.0)))
    assert level is not None and level.hip_drop == pytest.approx(0.0, abs=0.005)


def test_the_analytic_jacobian_matches_finite_differences_with_a_drop() -> None:
    rng = np.random.default_rng(1)
    kin = Kinematics(dataclasses.replace(SHAPE, hip_drop=0.06))
    R0, t0 = rotvec_to_matrix(rng.normal(size=3)), np.array([0.1, 0.2, 3.0])
    q0 = rng.normal(size=len(DOFS)) * 0.5
    base = kin.pose(R0, t0, q0)
    hips = [m for m, (lm, _, _) in enumerate(MARKERS) if lm in (23, 24)]
    flex = [6 + k for k, d in enumerate(DOFS) if d.channel.startswith("hip_flexion")]
    assert np.abs(base.J[hips][:, :, flex]).max() > 0.01  # the thighs move their hip landmarks
    assert_jacobian_matches_finite_differences(kin, R0, t0, q0)
