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
    R_const, root_const = walk(t, np.full_like(t, 12.0), speed=1.2)
    filtered = pelvis_rotation(R_const, t, root_const, spec=FilterSpec())  # through the 6 Hz filter
    np.testing.assert_allclose(filtered[1:], 12.0, atol=1.0)


def test_circular_walk_recovers_the_yaw_after_two_seconds() -> None:
    t = np.arange(600) / 30
    yaw = np.full_like(t, -8.0)
    R, root = walk(t, yaw, speed=1.2, radius=5.0)
    got = pelvis_rotation(R, t, root, spec=FilterSpec())
    late = t >= 2.0
    np.testing.assert_allclose(got[late], yaw[late], atol=2.0)
    # the input really turns (by about 275 degrees), so the check above is not a straight line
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


def test_scalar_and_vectorised_heading_removal_agree() -> None:
    up = np.array(UP)
    rest = Rotation.random(random_state=1).as_matrix()
    hr = HeadingRemoval(up, rest.T @ up)
    R = Rotation.random(200, random_state=2).as_matrix()
    batch = hr(R)
    np.testing.assert_allclose(np.array([hr(r) for r in R]), batch, atol=1e-12)
    b = rest.T @ up
    flip_axis = np.cross(b, [1.0, 0.0, 0.0])
    upside_down = rest @ matrix_from_axis_angle(flip_axis / np.linalg.norm(flip_axis), math.pi)
    assert np.isnan(hr(upside_down)).all() and np.isnan(hr(upside_down[None])).all()


def test_travel_series_matches_the_streaming_smoother() -> None:
    from core.pelvis import TravelDirection, travel_velocity_series

    r = np.random.default_rng(3)
    n = 3000
    t = np.cumsum(r.uniform(0.02, 0.05, n))
    t[1000:] += 1.0  # a long gap restarts the smoother
    root = np.cumsum(r.normal(scale=0.05, size=(n, 3)), axis=0)
    root[500:520] = np.nan
    root[700, 1] = np.nan
    spec = PelvisSpec()
    travel = TravelDirection(spec, UP)
    ref = np.full((n, 3), np.nan)
    for i in range(n):
        v = travel.update(float(t[i]), tuple(root[i]) if np.isfinite(root[i]).all() else None)
        if v is not None:
            ref[i] = v
    got = travel_velocity_series(t, root, spec, UP)
    np.testing.assert_array_equal(np.isnan(got), np.isnan(ref))
    np.testing.assert_allclose(got, ref, atol=1e-12, equal_nan=True)
    assert travel.update(float(t[-1]), tuple(root[-1])) is None  # time not advancing: restart


def test_scalar_and_vectorised_yaw_agree() -> None:
    from core.pelvis import relative_yaw_deg_array

    r = np.random.default_rng(4)
    f = r.normal(size=(500, 3))
    v = r.normal(size=(500, 3)) * r.uniform(0, 2, (500, 1))
    v[::7] = np.nan
    f[::11] = [0.0, 1.0, 0.0]
    got = relative_yaw_deg_array(f, v, UP, 0.3)
    ref = [relative_yaw_deg(tuple(fi), None if np.isnan(vi).any() else tuple(vi), UP, 0.3)
           for fi, vi in zip(f, v, strict=True)]
    np.testing.assert_allclose(got, ref, atol=1e-12, equal_nan=True)
