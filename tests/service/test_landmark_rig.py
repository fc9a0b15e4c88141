"""The landmark rig + the geometric MediaPipe table recover joint angles from stick figures.

Two independent constructions: stick figures posed by explicit trigonometry (which checks the
table's signs against anatomy), and figures built from segment frames that the table's own
inverse produced (which checks combined, out-of-plane poses and the heading independence).
"""

from __future__ import annotations

import numpy as np
import pytest

from core.extractor import extract_batch
from core.filters import FilterSpec
from core.rig.landmark_rig import (
    LANDMARKS,
    RIG_FROM_MEDIAPIPE,
    SEGMENTS,
    rig_confidence,
    rig_rotations,
)
from core.synthetic import pose_from_angles
from core.tables import load_table

TABLE = load_table("mediapipe_landmarks")
IDX = {n: i for i, n in enumerate(LANDMARKS)}
SIDE_WORD = {"r": "right", "l": "left"}
LATERAL = {"r": 1.0, "l": -1.0}  # +Z is the subject's right
THIGH, SHANK, UPPER_ARM, FOREARM, TRUNK = 0.42, 0.40, 0.30, 0.26, 0.50
HALF_HIPS, HALF_SHOULDERS = 0.09, 0.18


def rz(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])


def rx(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[1.0, 0.0, 0.0], [0.0, np.cos(a), -np.sin(a)], [0.0, np.sin(a), np.cos(a)]])


def ry(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]])


DOWN = np.array([0.0, -1.0, 0.0])


def to_mediapipe(body: dict[str, np.ndarray], heading_deg: float = 0.0) -> np.ndarray:
    """Landmarks [33, 3] in MediaPipe's world frame from body-frame points (X ant, Y up, Z right)."""
    lm = np.zeros((33, 3))
    turn = ry(heading_deg)
    for name, p in body.items():
        lm[IDX[name]] = RIG_FROM_MEDIAPIPE.T @ (turn @ p)
    mid = 0.5 * (lm[IDX["left_hip"]] + lm[IDX["right_hip"]])
    return lm - mid  # MediaPipe's world landmarks are hip-centred


def stick_figure(heading_deg: float = 0.0, **deg: float) -> np.ndarray:
    """A stick figure posed by explicit planar trigonometry, in MediaPipe world coordinates.

    Keywords (degrees, default 0): hip_flex_r, hip_abd_r, knee_flex_r, ankle_dorsi_r,
    shoulder_flex_r, shoulder_abd_r, elbow_flex_r (and _l), trunk_lean (forward).
    Flexion-type angles act in the sagittal plane, abduction in the frontal plane; a limb is
    either flexed or abducted, never both, so each expected angle is exact.
    """
    g = lambda k: float(deg.get(k, 0.0))  # noqa: E731
    body: dict[str, np.ndarray] = {}
    trunk = rz(-g("trunk_lean")) @ np.array([0.0, TRUNK, 0.0])
    for s, w in SIDE_WORD.items():
        lat = LATERAL[s]
        hip = np.array([0.0, 0.0, lat * HALF_HIPS])
        # abduction moves the distal end laterally; flexion anteriorly
        thigh_rot = rx(-lat * g(f"hip_abd_{s}")) if g(f"hip_abd_{s}") else rz(g(f"hip_flex_{s}"))
        knee = hip + thigh_rot @ (THIGH * DOWN)
        shank_rot = thigh_rot @ rz(-g(f"knee_flex_{s}"))
        ankle = knee + shank_rot @ (SHANK * DOWN)
        foot_rot = shank_rot @ rz(g(f"ankle_dorsi_{s}"))
        body |= {f"{w}_hip": hip, f"{w}_knee": knee, f"{w}_ankle": ankle,
                 f"{w}_heel": ankle + foot_rot @ np.array([-0.05, -0.07, 0.0]),
                 f"{w}_foot_index": ankle + foot_rot @ np.array([0.16, -0.07, 0.0])}
        shoulder = trunk + rz(-g("trunk_lean")) @ np.array([0.0, 0.0, lat * HALF_SHOULDERS])
        if g(f"shoulder_abd_{s}"):
            b = np.radians(g(f"shoulder_abd_{s}"))
            arm_dir = np.array([0.0, -np.cos(b), lat * np.sin(b)])
            fore_dir = arm_dir
        else:
            arm_rot = rz(-g("trunk_lean")) @ rz(g(f"shoulder_flex_{s}"))
            arm_dir = arm_rot @ DOWN
            fore_dir = arm_rot @ rz(g(f"elbow_flex_{s}")) @ DOWN
        elbow = shoulder + UPPER_ARM * arm_dir
        body |= {f"{w}_shoulder": shoulder, f"{w}_elbow": elbow,
                 f"{w}_wrist": elbow + FOREARM * fore_dir}
    body["nose"] = trunk + np.array([0.05, 0.2, 0.0])
    for name in LANDMARKS:  # face and hand points the rig does not use
        body.setdefault(name, body["nose"])
    return to_mediapipe(body, heading_deg)


def angles_of(landmarks: np.ndarray) -> dict[str, np.ndarray]:
    lm = np.asarray(landmarks)
    if lm.ndim == 2:
        lm = lm[None]
    R = rig_rotations(lm)
    series = extract_batch(TABLE, R, np.arange(len(lm)) / 30.0, segments=SEGMENTS,
                           filter=FilterSpec(kind="none"))
    return {c.name: series.angles[:, i] for i, c in enumerate(series.channels)}


SINGLE_PLANE = [
    ({"hip_flex_r": 35.0, "knee_flex_r": 50.0}, {"hip_flexion_r": 35.0, "knee_angle_r": 50.0}),
    ({"hip_flex_l": -15.0}, {"hip_flexion_l": -15.0}),
    ({"hip_abd_r": 25.0}, {"hip_adduction_r": -25.0, "hip_flexion_r": 0.0}),
    ({"hip_abd_l": 20.0}, {"hip_adduction_l": -20.0, "hip_flexion_l": 0.0}),
    ({"knee_flex_l": 70.0, "ankle_dorsi_l": 15.0}, {"knee_angle_l": 70.0, "ankle_angle_l": 15.0}),
    ({"ankle_dorsi_r": -25.0}, {"ankle_angle_r": -25.0}),
    ({"shoulder_flex_r": 90.0, "elbow_flex_r": 45.0}, {"arm_flex_r": 90.0, "elbow_flex_r": 45.0}),
    ({"shoulder_flex_l": 40.0, "elbow_flex_l": 100.0}, {"arm_flex_l": 40.0, "elbow_flex_l": 100.0}),
    ({"shoulder_abd_r": 90.0}, {"arm_add_r": -90.0, "arm_flex_r": 0.0}),
    ({"shoulder_abd_l": 60.0}, {"arm_add_l": -60.0}),
    ({"trunk_lean": 30.0}, {"lumbar_extension": -30.0, "lumbar_bending": 0.0}),
]


@pytest.mark.parametrize("heading", [0.0, 90.0, -135.0])
@pytest.mark.parametrize(("pose", "expected"), SINGLE_PLANE)
def test_explicit_stick_figures_are_recovered(pose: dict[str, float], expected: dict[str, float],
                                              heading: float) -> None:
    got = angles_of(stick_figure(heading, **pose))
    for name, value in expected.items():
        assert got[name][0] == pytest.approx(value, abs=1.0), name
    straight = {"knee_angle_r": "knee_flex_r", "knee_angle_l": "knee_flex_l",
                "elbow_flex_r": "elbow_flex_r", "elbow_flex_l": "elbow_flex_l"}
    for channel, key in straight.items():
        if key not in pose:
            assert got[channel][0] == pytest.approx(0.0, abs=1.0), channel


def test_neutral_standing_reads_zero_everywhere() -> None:
    got = angles_of(stick_figure(37.0))
    for name, value in got.items():
        if name != "pelvis_rotation":
            assert value[0] == pytest.approx(0.0, abs=1e-6), name
    assert np.isnan(got["pelvis_rotation"][0])  # no root: the travel surrogate is undefined


def landmarks_from_frames(R: np.ndarray, heading_deg: float) -> np.ndarray:
    """Landmarks of a figure whose segments have rig-world rotations R [J, 3, 3]."""
    seg = {n: R[i] for i, n in enumerate(SEGMENTS)}
    body: dict[str, np.ndarray] = {}
    mid_sh = seg["torso"] @ np.array([0.0, TRUNK, 0.0])
    for s, w in SIDE_WORD.items():
        lat = LATERAL[s]
        hip = seg["pelvis"] @ np.array([0.0, 0.0, lat * HALF_HIPS])
        knee = hip + seg[f"femur_{s}"] @ (THIGH * DOWN)
        ankle = knee + seg[f"tibia_{s}"] @ (SHANK * DOWN)
        foot = seg[f"foot_{s}"]
        shoulder = mid_sh + seg["torso"] @ np.array([0.0, 0.0, lat * HALF_SHOULDERS])
        elbow = shoulder + seg[f"humerus_{s}"] @ (UPPER_ARM * DOWN)
        body |= {f"{w}_hip": hip, f"{w}_knee": knee, f"{w}_ankle": ankle,
                 f"{w}_heel": ankle + foot @ np.array([-0.05, -0.07, 0.0]),
                 f"{w}_foot_index": ankle + foot @ np.array([0.16, -0.07, 0.0]),
                 f"{w}_shoulder": shoulder, f"{w}_elbow": elbow,
                 f"{w}_wrist": elbow + seg[f"forearm_{s}"] @ (FOREARM * DOWN)}
    for name in LANDMARKS:
        body.setdefault(name, mid_sh)
    return to_mediapipe(body, heading_deg)


def test_combined_poses_from_the_table_inverse_are_recovered() -> None:
    rng = np.random.default_rng(7)
    T = 60
    targets: dict[str, np.ndarray] = {
        "pelvis_list": rng.uniform(-10, 10, T),
        "lumbar_extension": rng.uniform(-40, 15, T),
        "lumbar_bending": rng.uniform(-20, 20, T),
        "lumbar_rotation": rng.uniform(-30, 30, T),
    }
    for s in ("r", "l"):
        targets |= {
            f"hip_flexion_{s}": rng.uniform(-20, 90, T), f"hip_adduction_{s}": rng.uniform(-30, 15, T),
            f"hip_rotation_{s}": rng.uniform(-30, 30, T), f"knee_angle_{s}": rng.uniform(30, 120, T),
            f"ankle_angle_{s}": rng.uniform(-30, 20, T), f"foot_rotation_{s}": rng.uniform(-20, 20, T),
            f"arm_flex_{s}": rng.uniform(-30, 100, T), f"arm_add_{s}": rng.uniform(-80, 10, T),
            f"arm_rot_{s}": rng.uniform(-40, 40, T), f"elbow_flex_{s}": rng.uniform(30, 130, T),
        }
    tilt = np.stack([targets["pelvis_list"], np.zeros(T), np.zeros(T)], axis=-1)  # about X (forward)
    R = pose_from_angles(TABLE, targets, segments=SEGMENTS, pelvis_tilt_rotvec_deg=tilt)
    headings = rng.uniform(-180, 180, T)
    lm = np.stack([landmarks_from_frames(R[k], headings[k]) for k in range(T)])
    got = angles_of(lm)
    for name, want in targets.items():
        np.testing.assert_allclose(got[name], want, atol=1.0, err_msg=name)


def test_a_limb_passing_through_straight_does_not_flip() -> None:
    knee = np.concatenate([np.linspace(40, -8, 25), np.linspace(-8, 40, 25)])
    lm = np.stack([stick_figure(60.0, hip_flex_r=20.0, knee_flex_r=k, shoulder_flex_r=30.0,
                                elbow_flex_r=k) for k in knee])
    R = rig_rotations(lm)
    femur_z, pelvis_z = R[:, SEGMENTS.index("femur_r"), :, 2], R[:, SEGMENTS.index("pelvis"), :, 2]
    humerus_z, torso_z = R[:, SEGMENTS.index("humerus_r"), :, 2], R[:, SEGMENTS.index("torso"), :, 2]
    assert np.min(np.sum(femur_z * pelvis_z, axis=1)) > 0.99
    assert np.min(np.sum(humerus_z * torso_z, axis=1)) > 0.99
    got = angles_of(lm)
    np.testing.assert_allclose(got["knee_angle_r"], knee, atol=1.0)  # hyperextension reads < 0
    np.testing.assert_allclose(got["elbow_flex_r"], knee, atol=1.0)
    np.testing.assert_allclose(got["hip_rotation_r"], 0.0, atol=1.0)


def test_rig_outputs_proper_rotations_and_nan_for_degenerate_input() -> None:
    lm = stick_figure(10.0, hip_flex_r=30.0, knee_flex_r=45.0)
    R = rig_rotations(lm)
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    bad = lm.copy()
    bad[IDX["right_knee"]] = bad[IDX["right_hip"]]  # zero-length thigh
    Rb = rig_rotations(bad)
    assert np.isnan(Rb[SEGMENTS.index("femur_r")]).all()
    assert np.isfinite(Rb[SEGMENTS.index("femur_l")]).all()
    with pytest.raises(ValueError, match=r"expected shape \[\.\.\., 33, 3\]"):
        rig_rotations(np.zeros((17, 3)))


def test_segment_confidence_is_the_weakest_defining_landmark() -> None:
    vis = np.ones(33)
    vis[IDX["left_knee"]] = 0.2
    conf = rig_confidence(vis)
    assert conf[SEGMENTS.index("femur_l")] == pytest.approx(0.2)
    assert conf[SEGMENTS.index("tibia_l")] == pytest.approx(0.2)
    assert conf[SEGMENTS.index("femur_r")] == pytest.approx(1.0)
