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
    SEGMENTS,
    rig_confidence,
    rig_rotations,
)
from core.synthetic import pose_from_angles
from core.tables import load_table
from tests.service.stick_figures import (
    DOWN,
    FOREARM,
    HALF_HIPS,
    HALF_SHOULDERS,
    IDX,
    LATERAL,
    SHANK,
    SIDE_WORD,
    THIGH,
    TRUNK,
    UPPER_ARM,
    stick_figure,
    to_mediapipe,
)

TABLE = load_table("mediapipe_landmarks")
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
