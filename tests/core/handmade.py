"""A hand-made body model and table for tests: orthonormal anatomical axes, unit weights.

Every segment frame has x medio-lateral (the same direction on both sides), y along the bone
(up) and z anterior, and the rest pose is identity, so the expected angles of a motion built
as ``R_swing @ R_twist`` about these axes are known exactly. Signs follow Table A1's pattern:
flexion +1 on both sides, adduction and rotation +1 right / -1 left.
"""

from __future__ import annotations

from typing import Any

from core.tables import Skeleton, Table, parse_skeleton, parse_table

X, Y, Z = [1, 0, 0], [0, 1, 0], [0, 0, 1]
ROLES = {
    "pelvis": "pelvis", "chest": "chest",
    "upper_leg_l": "thigh_l", "upper_leg_r": "thigh_r", "lower_leg_l": "shank_l",
    "lower_leg_r": "shank_r", "foot_l": "foot_l", "foot_r": "foot_r",
    "upper_arm_l": "arm_l", "upper_arm_r": "arm_r", "forearm_l": "forearm_l",
    "forearm_r": "forearm_r",
}
SEGMENTS = list(ROLES.values())


def skeleton(up: list[float] | None = None) -> Skeleton:
    return parse_skeleton({
        "format": "skeleton", "format_version": 1, "body_model": "HANDMADE",
        "up": up or [0, 1, 0], "pelvis_forward": Z, "rest_pose": "identity", "roles": ROLES,
    }, doc="handmade skeleton")


def _ch(name: str, weights: list[float], sign: Any, role: str = "clinical") -> dict[str, Any]:
    out: dict[str, Any] = {"name": name, "label": name.replace("_", " "), "role": role,
                           "weights": weights, "offset_deg": 0.0, "sign": sign,
                           "positive": "test"}
    if role == "clinical":
        out["regime"] = "strong"
    return out


def table_doc(*, pelvis_rotation_sign: int = 1, offsets: dict[str, float] | None = None) -> dict[str, Any]:
    both, mirror = {"r": 1, "l": 1}, {"r": 1, "l": -1}
    doc: dict[str, Any] = {
        "format": "clinical-angle-table", "format_version": 1, "id": "handmade",
        "version": "0", "title": "hand-made test table", "body_model": "HANDMADE",
        "estimator": "test", "status": "validated", "provenance": {"source": "tests"},
        "joints": [
            {"name": "pelvis", "parent": None, "child": "pelvis", "e1": X, "e2": Y, "e3": Z,
             "channels": [
                 _ch("pelvis_tilt", [1, 0, 0], 1), _ch("pelvis_list", [0, 0, 1], 1),
                 {"name": "pelvis_rotation", "label": "pelvis rotation", "role": "informational",
                  "source": "travel_yaw", "offset_deg": 0.0, "sign": pelvis_rotation_sign,
                  "positive": "test"},
             ]},
            {"name": "hip", "sides": ["r", "l"], "parent": "pelvis",
             "child": {"r": "thigh_r", "l": "thigh_l"}, "e1": Y, "e2": X, "e3": Z,
             "channels": [_ch("hip_flexion", [0, 1, 0], both), _ch("hip_adduction", [0, 0, 1], mirror),
                          _ch("hip_rotation", [1, 0, 0], mirror)]},
            {"name": "knee", "sides": ["r", "l"], "parent": {"r": "thigh_r", "l": "thigh_l"},
             "child": {"r": "shank_r", "l": "shank_l"}, "e1": X, "e2": Y, "e3": Z,
             "channels": [_ch("knee_angle", [1, 0, 0], both),
                          _ch("knee_c1", [0, 1, 0], both, "informational"),
                          _ch("knee_c2", [0, 0, 1], both, "informational")]},
            {"name": "trunk", "parent": "pelvis", "child": "chest", "e1": Y, "e2": X, "e3": Z,
             "channels": [_ch("lumbar_extension", [0, 1, 0], 1), _ch("lumbar_bending", [0, 0, 1], 1),
                          _ch("lumbar_rotation", [1, 0, 0], 1)]},
            {"name": "shoulder", "sides": ["r", "l"], "parent": "chest",
             "child": {"r": "arm_r", "l": "arm_l"}, "e1": Y, "e2": X, "e3": Z,
             "channels": [_ch("arm_flex", [0, 1, 0], both), _ch("arm_add", [0, 0, 1], mirror),
                          _ch("arm_rot", [1, 0, 0], mirror)]},
        ],
    }
    for joint in doc["joints"]:
        for ch in joint["channels"]:
            ch["offset_deg"] = (offsets or {}).get(ch["name"], 0.0)
    return doc


def table(**kwargs: Any) -> Table:
    up = kwargs.pop("up", None)
    return parse_table(table_doc(**kwargs), doc="handmade", skeleton=skeleton(up))
