"""The stateful extractor and its batch twin: known motions, rest pose, mirroring, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from core.extractor import AngleExtractor, extract_batch, joint_components
from core.filters import FilterSpec
from core.limits import load_joint_limits
from core.rotations import matrix_from_axis_angle, matrix_from_rotvec
from core.synthetic import pose_from_angles, squat_angles, walking_path
from core.tables import load_table
from tests.core import handmade

OFF = FilterSpec(kind="none")
rng = np.random.default_rng(7)


def index(chans: tuple, name: str) -> int:
    return [c.name for c in chans].index(name)


def hip_pose(flex: float, add: float, rot: float, side: str = "r") -> np.ndarray:
    """World rotations of the hand-made skeleton with one hip moved (degrees)."""
    R = np.broadcast_to(np.eye(3), (len(handmade.SEGMENTS), 3, 3)).copy()
    swing = np.radians([flex, 0.0, add])  # about x (flexion) and z (adduction)
    motion = matrix_from_rotvec(swing) @ matrix_from_axis_angle(np.array([0.0, 1.0, 0.0]), math.radians(rot))
    R[handmade.SEGMENTS.index(f"thigh_{side}")] = motion
    return R


def test_known_hip_motion_is_recovered_exactly() -> None:
    table = handmade.table()
    # poses up to 89 degrees on every axis, beyond the joint limits: kept (blank=False) to test
    # the decomposition's arithmetic, not the plausibility rule (tests/core/test_plausibility.py)
    ex = AngleExtractor(table, segments=handmade.SEGMENTS, filter=OFF, blank=False)
    chans = ex.channels
    t = np.arange(600) / 60
    smooth = 89 * np.sin(np.outer(t, [1.3, 0.7, 2.1]) + np.array([0.0, 1.0, 2.0]))  # continuous
    poses = np.concatenate([smooth, rng.uniform(-89, 89, size=(200, 3))])
    times = np.concatenate([t, t[-1] + 1.0 + np.arange(200)])  # independent poses, 1 s apart
    for (f, a, r), ti in zip(poses, times, strict=True):
        frame = ex.update(hip_pose(f, a, r), t=ti)
        assert frame.valid, frame.reason
        got = frame.angles
        assert got[index(chans, "hip_flexion_r")] == pytest.approx(f, abs=1e-9)
        assert got[index(chans, "hip_adduction_r")] == pytest.approx(a, abs=1e-9)
        assert got[index(chans, "hip_rotation_r")] == pytest.approx(r, abs=1e-9)
        assert got[index(chans, "hip_flexion_l")] == pytest.approx(0.0, abs=1e-9)


def test_rest_pose_gives_the_offsets() -> None:
    table = load_table("soma_gemx")
    segments = list(table.skeleton.roles.values())
    rest = Rotation.random(len(segments), random_state=3).as_matrix()
    ex = AngleExtractor(table, segments=segments, rest=rest, filter=OFF)
    frame = ex.update(rest, t=0.0)
    assert frame.valid
    expected = []
    for joint in table.joints:
        for _side in joint.sides:
            expected += [math.nan if c.source == "travel_yaw" else c.offset_deg for c in joint.channels]
    np.testing.assert_allclose(frame.angles, expected, atol=1e-9)
    # the same rest pose seen from a camera turned about the up axis: still the offsets
    turn = matrix_from_axis_angle(np.array(table.skeleton.up), 2.0)
    frame = ex.update(turn @ rest, t=0.1)
    np.testing.assert_allclose(frame.angles, expected, atol=1e-9)


def test_soma_round_trip_through_the_tables_inverse() -> None:
    table = load_table("soma_gemx")
    segments = list(table.skeleton.roles.values())
    t = np.arange(240) / 60
    targets = squat_angles(t, reps=2, duration_s=4.0)
    targets["hip_rotation_r"] = 10 * np.sin(t)
    targets["arm_rot_l"] = -20 * np.cos(t)
    rest = Rotation.random(len(segments), random_state=5).as_matrix()
    R = pose_from_angles(table, targets, segments=segments, rest=rest,
                         pelvis_tilt_rotvec_deg=(0, 0, 0), heading_deg=30 * t)
    series = extract_batch(table, R, t, segments=segments, rest=rest, filter=OFF)
    for name, values in targets.items():
        np.testing.assert_allclose(series.angles[:, index(series.channels, name)], values, atol=1e-9,
                                   err_msg=name)


def test_mirror_symmetry_with_per_side_signs() -> None:
    table = handmade.table()
    ex = AngleExtractor(table, segments=handmade.SEGMENTS, filter=OFF, blank=False)  # any rotation
    chans = ex.channels
    mirror = np.array([1.0, -1.0, -1.0])
    for i, rv in enumerate(rng.uniform(-1.2, 1.2, size=(200, 3))):  # 1 s apart: no unwrapping
        R = np.broadcast_to(np.eye(3), (len(handmade.SEGMENTS), 3, 3)).copy()
        R[handmade.SEGMENTS.index("thigh_r")] = matrix_from_rotvec(rv)
        R[handmade.SEGMENTS.index("thigh_l")] = matrix_from_rotvec(rv * mirror)
        R[handmade.SEGMENTS.index("arm_r")] = matrix_from_rotvec(rv[::-1])
        R[handmade.SEGMENTS.index("arm_l")] = matrix_from_rotvec(rv[::-1] * mirror)
        got = ex.update(R, t=float(i)).angles
        for name in ("hip_flexion", "hip_adduction", "hip_rotation", "arm_flex", "arm_add", "arm_rot"):
            assert got[index(chans, f"{name}_r")] == pytest.approx(got[index(chans, f"{name}_l")], abs=1e-9)
        assert abs(got[index(chans, "hip_adduction_r")]) > 0 or abs(rv[2]) < 1e-6


def one_segment(segment: str, angle_deg: float, axis: tuple[float, float, float] = (1.0, 0, 0)) -> np.ndarray:
    """Hand-made skeleton at rest but for one segment turned about ``axis`` (world = parent)."""
    R = np.broadcast_to(np.eye(3), (len(handmade.SEGMENTS), 3, 3)).copy()
    R[handmade.SEGMENTS.index(segment)] = matrix_from_axis_angle(np.array(axis), math.radians(angle_deg))
    return R


def wrap(x: np.ndarray) -> np.ndarray:
    """Degrees onto (-180, 180]."""
    return 180.0 - np.mod(180.0 - x, 360.0)


@pytest.mark.parametrize(("segment", "channel", "offset", "top"), [
    ("shank_r", "knee_angle_r", -100.0, 260.0),  # knee flexion is the twist: c0 passes its half-turn
    ("arm_r", "arm_flex_r", -60.0, 230.0),  # shoulder flexion is a swing: c1 passes its half-turn
])
def test_components_are_unwrapped_through_half_turns(segment: str, channel: str, offset: float,
                                                      top: float) -> None:
    table = handmade.table(offsets={channel[:-2]: offset})  # theta = c + offset stays in its limits
    # (within the unwrapping's limits; its start lies below the plausible range: kept, not blanked)
    ex = AngleExtractor(table, segments=handmade.SEGMENTS, filter=OFF, blank=False)
    k = index(ex.channels, channel)
    angles = np.linspace(0, top, int(top) + 1)
    R = np.array([one_segment(segment, a) for a in angles])
    t = np.arange(len(angles)) / 100
    out = [ex.update(r, ti).angles[k] for r, ti in zip(R, t, strict=True)]
    np.testing.assert_allclose(out, angles + offset, atol=1e-9)
    series = extract_batch(table, R, t, segments=handmade.SEGMENTS, filter=OFF, blank=False)
    np.testing.assert_allclose(series.angles[:, k], angles + offset, atol=1e-9)


@pytest.mark.parametrize(("segment", "channel", "top"), [
    ("shank_r", "knee_angle_r", 400.0),  # limits [-30, 170]
    ("arm_r", "arm_flex_r", 300.0),  # limits [-90, 180]
])
def test_a_channel_leaving_its_limits_goes_back_to_the_principal_branch(segment: str, channel: str,
                                                                        top: float) -> None:
    table = handmade.table()
    ex = AngleExtractor(table, segments=handmade.SEGMENTS, filter=OFF, blank=False)  # the branch only
    k = index(ex.channels, channel)
    angles = np.linspace(0, top, int(top) + 1)
    R = np.array([one_segment(segment, a) for a in angles])
    t = np.arange(len(angles)) / 100
    out = np.array([ex.update(r, ti).angles[k] for r, ti in zip(R, t, strict=True)])
    series = extract_batch(table, R, t, segments=handmade.SEGMENTS, filter=OFF, blank=False)
    np.testing.assert_allclose(series.angles[:, k], out, atol=1e-9, rtol=0)
    np.testing.assert_allclose(wrap(out - angles), 0.0, atol=1e-9)  # the same rotation
    assert np.all(np.abs(out) <= 180.0 + 1e-9)
    np.testing.assert_allclose(out[angles > 181], angles[angles > 181] - 360.0, atol=1e-9)
    # by default, what is left outside the limits is blanked and flagged, the rest unchanged
    lo, hi = load_joint_limits().range(channel)
    outside = (out < lo) | (out > hi)
    assert outside.any()
    blanked = extract_batch(table, R, t, segments=handmade.SEGMENTS, filter=OFF)
    np.testing.assert_array_equal(np.isnan(blanked.angles[:, k]), outside)
    np.testing.assert_array_equal(blanked.implausible[:, k], outside)
    np.testing.assert_allclose(blanked.angles[~outside, k], out[~outside], atol=1e-9)


def sinusoid_poses(n: int, max_amplitude_deg: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """World rotation vectors ``A sin(2 pi f t + p)`` per segment and axis (as bench/extract.py)."""
    r = np.random.default_rng(seed)
    amp = np.radians(r.uniform(10.0, max_amplitude_deg, (12, 3)))
    freq, phase = r.uniform(0.2, 1.5, (12, 3)), r.uniform(0.0, 2 * np.pi, (12, 3))
    t = np.arange(n) / 60.0
    return t, matrix_from_rotvec(amp * np.sin(2 * np.pi * freq * t[:, None, None] + phase))


@pytest.mark.parametrize("amplitude", [60.0, 150.0])
def test_streaming_equals_batch_on_deep_motion(amplitude: float) -> None:
    table = load_table("soma_gemx")
    segments = list(table.skeleton.roles.values())
    rest = np.broadcast_to(np.eye(3), (len(segments), 3, 3))
    t, R = sinusoid_poses(1500, amplitude)
    t[700:] += 1.0  # a gap: restart
    ex = AngleExtractor(table, segments=segments, rest=rest, filter=OFF)
    stream = np.array([ex.update(r, ti).angles for r, ti in zip(R, t, strict=True)])
    series = extract_batch(table, R, t, segments=segments, rest=rest, filter=OFF)
    np.testing.assert_allclose(series.angles, stream, atol=1e-9, rtol=0)
    comps = joint_components(table, R, segments=segments, rest=rest)
    assert (np.linalg.norm(comps[..., 1:], axis=-1) > 90).any(), "deep: swings beyond 90 degrees"


def noisy_recording(n: int = 600, seed: int = 1) -> dict:
    """A SOMA squat walk with jittered times, dropped frames and every kind of bad frame."""
    table = load_table("soma_gemx")
    segments = list(table.skeleton.roles.values())
    r = np.random.default_rng(seed)
    t = np.cumsum(r.uniform(0.8 / 30, 1.2 / 30, n))
    t[200:] += 0.1  # a short gap (a few frames missing)
    t[400:] += 0.7  # a long gap
    R = pose_from_angles(table, squat_angles(t, reps=3, duration_s=t[-1]), segments=segments,
                         heading_deg=20 * np.sin(t))
    R = R @ matrix_from_rotvec(r.normal(scale=0.01, size=(n, len(segments), 3)))
    root, _ = walking_path(t, speed=1.0)
    root = root + r.normal(scale=0.003, size=root.shape)
    R[50, 3] = np.nan  # a missing segment
    R[51, 0, 0, 0] = np.inf
    R[52, 5] = -R[52, 5]  # a reflection
    R[53, 7] *= 1.5  # far from orthonormal
    R[54, 2] += 1e-3  # a near-rotation: repaired, accepted
    R[300:305] = np.nan  # rejected frames inside the stream
    t[120] = t[119]  # time did not advance
    t[121] = np.nan
    root[250:260] = np.nan  # root lost for a while
    return dict(table=table, segments=segments, R=R, t=t, root=root)


@pytest.mark.parametrize("spec", [FilterSpec(), FilterSpec(kind="none"), FilterSpec(kind="one_euro")])
def test_streaming_equals_batch(spec: FilterSpec) -> None:
    rec = noisy_recording()
    table, segments = rec["table"], rec["segments"]
    rest = np.broadcast_to(np.eye(3), (len(segments), 3, 3))
    ex = AngleExtractor(table, segments=segments, rest=rest, filter=spec)
    frames = [ex.update(R, t, root) for R, t, root in zip(rec["R"], rec["t"], rec["root"], strict=True)]
    series = extract_batch(table, rec["R"], rec["t"], segments=segments, rest=rest, root=rec["root"],
                           filter=spec)
    stream = np.array([f.angles for f in frames])
    np.testing.assert_allclose(series.angles, stream, atol=1e-9, rtol=0)
    assert series.valid.tolist() == [f.valid for f in frames]
    assert series.reasons == [f.reason for f in frames]
    assert not frames[54].reason and frames[54].valid
    pr = index(series.channels, "pelvis_rotation")
    assert np.isfinite(stream[100:110, pr]).all() and np.isnan(stream[250:260, pr]).all()
    assert ex.filter_info() == series.filter


def test_bad_frames_are_rejected_with_reasons_and_the_stream_goes_on() -> None:
    rec = noisy_recording()
    ex = AngleExtractor(rec["table"], segments=rec["segments"],
                        rest=np.broadcast_to(np.eye(3), (12, 3, 3)))
    frames = [ex.update(R, t, root) for R, t, root in zip(rec["R"], rec["t"], rec["root"], strict=True)]
    seg = rec["segments"]
    assert frames[50].reason == f"segment {seg[3]}: missing (all values NaN)"
    assert frames[51].reason == f"segment {seg[0]}: non-finite values"
    assert frames[52].reason.startswith(f"segment {seg[5]}: not a rotation (det = -1")
    assert frames[53].reason.startswith(f"segment {seg[7]}: not orthonormal")
    assert frames[120].reason.startswith("t: ") and "is not after the previous frame" in frames[120].reason
    assert frames[121].reason == "t: expected a finite time, got nan"
    assert frames[300].reason == "no pose: every segment is missing (all values NaN)"
    for i in (50, 51, 52, 53, 120, 121, 300):
        assert not frames[i].valid and np.isnan(frames[i].angles).all()
    for i in (49, 55, 122, 305):
        assert frames[i].valid and np.isfinite(frames[i].angles[:2]).all()


def test_malformed_frames_never_raise() -> None:
    table = handmade.table()
    ex = AngleExtractor(table, segments=handmade.SEGMENTS)
    good = np.broadcast_to(np.eye(3), (len(handmade.SEGMENTS), 3, 3))
    cases = [
        (np.eye(3), 0.0, None, r"R: expected shape \[12, 3, 3\], got \[3, 3\]"),
        (good[:5], 0.1, None, r"R: expected shape \[12, 3, 3\], got \[5, 3, 3\]"),
        ([["a"] * 3] * 3, 0.2, None, r"R: expected numbers"),
        (good, "soon", None, r"t: expected seconds as a number, got 'soon'"),
        (good, float("inf"), None, r"t: expected a finite time, got inf"),
        (good, 0.3, [1.0, 2.0], r"root: expected shape \[3\], got \[2\]"),
        (good, 0.4, "here", r"root: expected 3 numbers"),
    ]
    import re

    for R, t, root, message in cases:
        frame = ex.update(R, t, root)
        assert not frame.valid and re.search(message, frame.reason or ""), (frame.reason, message)
    assert ex.update(good, 0.5, [np.nan, 0, 0]).valid  # a non-finite root just means "no root"
    assert ex.update(good, 0.6).valid


def test_stream_setup_errors_are_raised_once_with_names() -> None:
    table = load_table("soma_gemx")
    segments = list(table.skeleton.roles.values())
    with pytest.raises(ValueError, match=r"lacks segment\(s\) \['LeftFoot'\] that table 'soma_gemx' needs"):
        AngleExtractor(table, segments=[s for s in segments if s != "LeftFoot"],
                       rest=np.broadcast_to(np.eye(3), (11, 3, 3)))
    with pytest.raises(ValueError, match=r"needs the body model's rest pose from the stream"):
        AngleExtractor(table, segments=segments)
    with pytest.raises(ValueError, match=r"rest: expected shape \[12, 3, 3\]"):
        AngleExtractor(table, segments=segments, rest=np.broadcast_to(np.eye(3), (3, 3, 3)))
    bad_rest = np.broadcast_to(np.eye(3), (12, 3, 3)).copy()
    bad_rest[4] *= -1
    with pytest.raises(ValueError, match=r"rest\[4\]: not a rotation"):
        AngleExtractor(table, segments=segments, rest=bad_rest)
    with pytest.raises(ValueError, match=r"up: expected a unit vector"):
        AngleExtractor(table, segments=segments, rest=bad_rest * 0 + np.eye(3), up=[0, 2, 0])


def test_extra_stream_segments_in_any_order_are_fine() -> None:
    table = handmade.table()
    segments = ["head", *reversed(handmade.SEGMENTS), "hand_r"]
    R = np.broadcast_to(np.eye(3), (len(segments), 3, 3)).copy()
    R[segments.index("thigh_l")] = matrix_from_rotvec([math.radians(30), 0, 0])
    R[0] = np.nan  # a segment the table does not read may be anything
    frame = AngleExtractor(table, segments=segments, filter=OFF).update(R, 0.0)
    assert frame.valid
    assert frame.angles[index(table.channels, "hip_flexion_l")] == pytest.approx(30.0)


def test_joint_components_for_calibration() -> None:
    table = handmade.table()
    R = np.stack([hip_pose(20, -10, 5), hip_pose(-30, 15, 40)])
    c = joint_components(table, R, segments=handmade.SEGMENTS)
    assert c.shape == (2, 1 + 2 + 2 + 1 + 2, 3)
    np.testing.assert_allclose(c[:, 1], [[5, 20, -10], [40, -30, 15]], atol=1e-9)


def test_check_inputs_off_still_checks_shape_and_time() -> None:
    table = handmade.table()
    ex = AngleExtractor(table, segments=handmade.SEGMENTS, check_inputs=False)
    good = np.broadcast_to(np.eye(3), (12, 3, 3))
    assert ex.update(good, 1.0).valid
    assert not ex.update(good[:3], 2.0).valid
    assert not ex.update(good, 0.5).valid
