"""Stick figures posed by explicit planar trigonometry, as MediaPipe world landmarks [33, 3].

Shared by the rig's tests, the ingest tests and the preview tests (a figure whose angles are
known exactly by construction).
"""

from __future__ import annotations

import numpy as np

from core.rig.landmark_rig import LANDMARKS, RIG_FROM_MEDIAPIPE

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
