"""The pelvis: heading removal and the travel-direction surrogate for pelvis rotation."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from core.extractor import AngleExtractor, extract_batch
from core.filters import FilterSpec
from core.pelvis import HeadingRemoval, PelvisSpec, relative_yaw_deg
from core.rotations import matrix_from_axis_angle, twist_angle
from core.synthetic import pose_from_angles, walking_path
from tests.core import handmade

UP = (0.0, -1.0, 0.0)  # the camera's -y
OFF = FilterSpec(kind="none")


def walk(t: np.ndarray, yaw: np.ndarray, **kwargs: float) -> tuple[np.ndarray, np.ndarray]:
    table = handmade.table(up=list(UP))
    root, heading = walking_path(t, up=UP, forward=(0, 0, 1), **kwargs)
    R = pose_from_angles(table, {}, segments=handmade.SEGMENTS, heading_deg=heading + yaw)
    return R, root


def pelvis_rotation(R: np.ndarray, t: np.ndarray, root: np.ndarray | None, spec: FilterSpec = OFF,
                    pelvis: PelvisSpec | None = None) -> np.ndarray:
    table = handmade.table(up=list(UP))
    series = extract_batch(table, R, t, segments=handmade.SEGMENTS, root=root, filter=spec,
                           pelvis=pelvis)
    return series.angles[:, [c.name for c in table.channels].index("pelvis_rotation")]


def test_straight_walk_recovers_the_pelvis_yaw() -> None:
    t = np.arange(300) / 30
    yaw = 12.0 + 6.0 * np.sin(2 * np.pi * 0.9 * t)
    R, root = walk(t, yaw, speed=1.2)
    got = pelvis_rotation(R, t, root)
    assert np.isnan(got[0])  # no velocity from a single position
    np.testing.assert_allclose(got[1:], yaw[1:], atol=1.0)
    filtered = pelvis_rotation(*walk(t, np.full_like(t, 12.0), speed=1.2)[:1], t,
                               walk(t, yaw, speed=1.2)[1], spec=FilterSpec())
    np.testing.assert_allclose(filtered[1:], 12.0, atol=1.0)


def test_circular_walk_recovers_the_yaw_after_two_seconds() -> None:
    t = np.arange(600) / 30
    yaw = np.full_like(t, -8.0)
    R, root = walk(t, yaw, speed=1.2, radius=5.0)
    got = pelvis_rotation(R, t, root, spec=FilterSpec())
    late = t >= 2.0
    np.testing.assert_allclose(got[late], yaw[late], atol=2.0)
    # without the smoother's trend term a plain low-pass of the velocity would lag: check the
    # turn is really being followed (heading changes by 275 degrees over the walk)
    assert np.ptp(walking_path(t, up=UP, radius=5.0, speed=1.2)[1]) > 200


def test_slow_or_missing_root_gives_nan() -> None:
    t = np.arange(120) / 30
    R, root = walk(t, np.zeros_like(t), speed=0.2)
    assert np.isnan(pelvis_rotation(R, t, root)).all()
    R, root = walk(t, np.zeros_like(t), speed=1.2)
    assert np.isnan(pelvis_rotation(R, t, None)).all()
    fast = pelvis_rotation(R, t, root, pelvis=PelvisSpec(min_speed_m_s=2.0))
    assert np.isnan(fast).all()


def test_pelvis_turned_left_of_travel_is_positive() -> None:
    v = (0.0, 0.0, 1.0)  # travelling along +z, up = -y
    left = matrix_from_axis_angle(np.array(UP), math.radians(20)) @ np.array([0.0, 0.0, 1.0])
    assert relative_yaw_deg(tuple(left), v, UP, 0.3) == pytest.approx(20.0)
    assert math.isnan(relative_yaw_deg((0.0, -1.0, 0.0), v, UP, 0.3))  # forward is vertical
    assert math.isnan(relative_yaw_deg((0.0, 0.0, 1.0), None, UP, 0.3))


def test_table_sign_and_offset_apply_to_the_surrogate() -> None:
    t = np.arange(90) / 30
    R, root = walk(t, np.full_like(t, 10.0), speed=1.2)
    table = handmade.table(up=list(UP), pelvis_rotation_sign=-1,
                           offsets={"pelvis_rotation": 3.0})
    series = extract_batch(table, R, t, segments=handmade.SEGMENTS, root=root, filter=OFF)
    k = [c.name for c in table.channels].index("pelvis_rotation")
    np.testing.assert_allclose(series.angles[1:, k], -10.0 + 3.0, atol=1e-6)


def test_tilt_and_list_do_not_depend_on_heading() -> None:
    table = handmade.table(up=list(UP))
    t = np.arange(360) / 30
    heading = np.linspace(0, 359, 360)  # a full turn, facing away from the camera half the time
    R = pose_from_angles(table, {}, segments=handmade.SEGMENTS, heading_deg=heading,
                         pelvis_tilt_rotvec_deg=(15.0, 0.0, 0.0))
    ex = AngleExtractor(table, segments=handmade.SEGMENTS, filter=OFF)
    out = np.array([ex.update(r, ti).angles for r, ti in zip(R, t, strict=True)])
    names = [c.name for c in table.channels]
    np.testing.assert_allclose(out[:, names.index("pelvis_tilt")], 15.0, atol=1e-9)
    np.testing.assert_allclose(out[:, names.index("pelvis_list")], 0.0, atol=1e-9)
    np.testing.assert_allclose(out[:, names.index("hip_flexion_r")], 0.0, atol=1e-9)


def test_heading_removal_matches_its_definition() -> None:
    up = np.array(UP)
    for seed in range(5):
        rest = Rotation.random(random_state=seed).as_matrix()
        R = Rotation.random(50, random_state=seed + 10).as_matrix()
        X = HeadingRemoval(up, rest.T @ up)(R)
        psi = twist_angle(R @ rest.T, np.broadcast_to(up, (50, 3)))  # heading of R_p R_rest^T
        expected = rest.T @ matrix_from_axis_angle(up, -psi) @ R  # R_rest^T H^T R_p
        np.testing.assert_allclose(X, expected, atol=1e-9)
