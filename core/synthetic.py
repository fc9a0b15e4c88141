"""Synthetic motions: world rotations built *from* target angles through a table's inverse.

For demos, benchmarks and tests only; nothing here is patient data. ``pose_from_angles`` runs
the extraction backwards: per (joint, side) row it solves ``theta = s (w . c) + delta`` for
the components ``c`` (with three component channels they must form an invertible system;
with fewer, the minimum-norm solution is taken, so unnamed components are zero for unit-weight
channels),
builds ``R_motion = R_swing(c1, c2) @ R_twist(c0)`` about the table axes and chains the segments
from the pelvis outwards, ``R_child = R_parent @ R_motion @ R_rest_local``. The pelvis is placed
from a heading about the up axis and a heading-free tilt (a rotation vector in the rest pelvis
frame, perpendicular to the up axis).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.rotations import matrix_from_axis_angle, matrix_from_rotvec
from core.tables import JointSpec, Side, Table

__all__ = ["pose_from_angles", "squat_angles", "walking_angles", "walking_path"]

Float = NDArray[np.float64]


def _row_components(joint: JointSpec, side: Side, targets: Mapping[str, Float], T: int) -> Float:
    """Components ``c [T, 3]`` (degrees) that give the row's targets (missing targets = 0)."""
    chans = [c for c in joint.channels if c.source == "components"]
    if not 1 <= len(chans) <= 3:
        raise ValueError(f"joint {joint.name}: synthesis needs 1 to 3 component channels, has {len(chans)}")
    A = np.array([c.sign[side] * np.asarray(c.weights) for c in chans])
    if np.linalg.matrix_rank(A) < len(chans):
        raise ValueError(f"joint {joint.name}: its channels' weights are not independent")
    rhs = np.stack([
        np.asarray(targets.get(c.name if side is None else f"{c.name}_{side}", np.zeros(T)))
        - c.offset_deg for c in chans
    ], axis=-1)
    out: Float = rhs @ np.linalg.pinv(A).T  # exact when A is square and invertible
    return out


def _motion_from_components(joint: JointSpec, c: Float) -> Float:
    """``R_swing @ R_twist`` ``[T, 3, 3]`` whose decomposition about the table axes gives ``c``."""
    e1, e2, e3 = (np.asarray(v) for v in (joint.e1, joint.e2, joint.e3))
    p = np.cross(e1, e2 if abs(np.dot(e1, e2)) < 0.9 else e3)
    p /= np.linalg.norm(p)
    q = np.cross(e1, p)
    basis = np.array([[p @ e2, q @ e2], [p @ e3, q @ e3]])
    ab = np.linalg.solve(basis, np.radians(c[:, 1:]).T).T  # swing = a p + b q
    swing = ab[:, :1] * p + ab[:, 1:] * q
    out: Float = matrix_from_rotvec(swing) @ matrix_from_axis_angle(e1, np.radians(c[:, 0]))
    return out


def pose_from_angles(
    table: Table,
    angles: Mapping[str, ArrayLike],
    *,
    segments: Sequence[str],
    rest: ArrayLike | None = None,
    up: ArrayLike | None = None,
    heading_deg: ArrayLike = 0.0,
    pelvis_tilt_rotvec_deg: ArrayLike = (0.0, 0.0, 0.0),
) -> Float:
    """World rotations ``R [T, J, 3, 3]`` for target channel angles ``angles[name] [T]``.

    Segments the table does not use keep their rest rotation. ``heading_deg [T]`` turns the
    whole body about ``up``; ``pelvis_tilt_rotvec_deg [T, 3]`` (or [3]) is the pelvis motion
    without heading in the rest pelvis frame; its component along the up axis is removed.
    """
    T = max([np.size(np.asarray(v)) for v in angles.values()] + [np.size(np.asarray(heading_deg))])
    targets = {k: np.broadcast_to(np.asarray(v, dtype=np.float64), (T,)) for k, v in angles.items()}
    J = len(segments)
    rest_arr = np.broadcast_to(np.eye(3), (J, 3, 3)) if rest is None else np.asarray(rest, dtype=np.float64)
    u = np.asarray(table.skeleton.up if up is None else up, dtype=np.float64)
    index = {n: i for i, n in enumerate(segments)}
    world = np.broadcast_to(rest_arr, (T, J, 3, 3)).copy()
    done: set[str] = set()
    pending = list(table.joints)
    while pending:
        progressed = False
        for joint in list(pending):
            roots = [joint.parent[s] for s in joint.sides]
            if any(p is not None and p not in done for p in roots):
                continue
            for side in joint.sides:
                c_idx = index[joint.child[side]]
                parent = joint.parent[side]
                if parent is None:
                    world[:, c_idx] = _pelvis_world(rest_arr[c_idx], u, heading_deg,
                                                    pelvis_tilt_rotvec_deg, T)
                else:
                    p_idx = index[parent]
                    motion = _motion_from_components(joint, _row_components(joint, side, targets, T))
                    rest_local = rest_arr[p_idx].T @ rest_arr[c_idx]
                    world[:, c_idx] = world[:, p_idx] @ motion @ rest_local
                done.add(joint.child[side])
            pending.remove(joint)
            progressed = True
        if not progressed:
            raise ValueError(f"joints {[j.name for j in pending]} have parents no joint produces")
    return world


def _pelvis_world(rest_p: Float, up: Float, heading_deg: ArrayLike, tilt: ArrayLike, T: int) -> Float:
    up_local = rest_p.T @ up
    tilt_v = np.broadcast_to(np.radians(np.asarray(tilt, dtype=np.float64)), (T, 3))
    tilt_v = tilt_v - (tilt_v @ up_local)[:, None] * up_local
    heading = np.broadcast_to(np.radians(np.asarray(heading_deg, dtype=np.float64)), (T,))
    out: Float = matrix_from_axis_angle(up, heading) @ rest_p @ matrix_from_rotvec(tilt_v)
    return out


def squat_angles(t: Float, *, reps: int, duration_s: float, depth: float = 1.0) -> dict[str, Float]:
    """Clinical targets (degrees) of ``reps`` smooth bodyweight squats over ``duration_s``.

    Each repetition goes standing -> bottom -> standing as ``(1 - cos)/2``; ``depth`` scales it
    (1.0: knee 95, hip 85, ankle 25 degrees at the bottom). Left and right are symmetric.
    """
    phase = np.clip(t / duration_s, 0.0, 1.0) * reps
    s = depth * 0.5 * (1.0 - np.cos(2.0 * math.pi * phase))
    out: dict[str, Float] = {}
    for side in ("r", "l"):
        out[f"knee_angle_{side}"] = 5.0 + 90.0 * s
        out[f"hip_flexion_{side}"] = 5.0 + 80.0 * s
        out[f"ankle_angle_{side}"] = 25.0 * s
        out[f"arm_flex_{side}"] = 10.0 + 70.0 * s
        out[f"elbow_flex_{side}"] = 10.0 + 5.0 * s
        out[f"arm_add_{side}"] = np.full_like(t, -10.0)
        out[f"hip_adduction_{side}"] = np.full_like(t, -3.0)
    out["lumbar_extension"] = -5.0 - 25.0 * s
    return out


def _bump(phase: Float, centre: float, width: float) -> Float:
    """A periodic Gaussian bump over the gait cycle (``phase`` in cycles), 1 at ``centre``."""
    d = (phase - centre + 0.5) % 1.0 - 0.5
    out: Float = np.exp(-0.5 * (d / width) ** 2)
    return out


def walking_angles(
    t: Float, *, cadence: float = 110.0, knee_peak_deg: tuple[float, float] = (60.0, 60.0),
    envelope: ArrayLike = 1.0,
) -> dict[str, Float]:
    """Clinical targets (degrees) of level walking at ``cadence`` steps/min; right initial
    contact at ``t = 0`` (and every stride ``120 / cadence`` s after), the left half a cycle
    later.

    Sagittal curves per side over the cycle (0 = contact): knee flexion about 5 at contact,
    about 18 in loading response (15 %), back near 5 in mid stance and a swing peak of
    ``knee_peak_deg`` (right, left) at 71 %; hip flexion about 29 at contact, -10 at 45 %
    (push-off), +30 at 95 %; ankle dorsiflexion -5 after contact, +10 in late stance, -15 at
    push-off (64 %); shoulder flexion opposite to the hip of its side, elbows following.
    ``envelope [T]`` (0..1) blends from standing (0) to walking (1), for gait initiation.
    """
    stride = 120.0 / cadence
    env = np.broadcast_to(np.asarray(envelope, dtype=np.float64), np.shape(t))
    out: dict[str, Float] = {}
    for side, shift, peak in (("r", 0.0, knee_peak_deg[0]), ("l", 0.5, knee_peak_deg[1])):
        phase = (t / stride - shift) % 1.0
        knee = 5.0 + 13.0 * _bump(phase, 0.14, 0.05) + (peak - 5.0) * _bump(phase, 0.71, 0.085)
        hip = 10.0 + 20.0 * np.cos(2.0 * math.pi * (phase - 0.95))
        ankle = (-5.0 * _bump(phase, 0.06, 0.035) + 10.0 * _bump(phase, 0.42, 0.1)
                 - 20.0 * _bump(phase, 0.64, 0.05))
        arm = 5.0 - 0.4 * (hip - 10.0)
        walking = {"knee_angle": knee, "hip_flexion": hip, "ankle_angle": ankle, "arm_flex": arm,
                   "elbow_flex": 20.0 + 0.5 * (arm - 5.0)}
        standing = {"knee_angle": 5.0, "hip_flexion": 5.0, "ankle_angle": 0.0, "arm_flex": 5.0,
                    "elbow_flex": 15.0}
        for joint, curve in walking.items():
            out[f"{joint}_{side}"] = standing[joint] + env * (curve - standing[joint])
        out[f"arm_add_{side}"] = np.full_like(t, -10.0)
        out[f"hip_adduction_{side}"] = np.full_like(t, -3.0)
    out["lumbar_extension"] = np.full_like(t, -3.0)
    return out


def walking_path(
    t: Float, *, speed: float = 1.2, radius: float | None = None,
    up: ArrayLike = (0.0, -1.0, 0.0), forward: ArrayLike = (0.0, 0.0, 1.0),
) -> tuple[Float, Float]:
    """Root positions ``[T, 3]`` (metres) and travel heading ``[T]`` (degrees about ``up``) of a
    walk at ``speed`` m/s along a straight line (``radius`` None) or a circle of ``radius``
    metres turning counter-clockwise about ``up``. Heading 0 travels along ``forward``
    projected on the horizontal plane; a pelvis whose heading (``pose_from_angles``) equals the
    travel heading plus ``y`` has a relative yaw of ``y`` when its rest forward axis is
    ``forward``."""
    u = np.asarray(up, dtype=np.float64)
    h0 = np.asarray(forward, dtype=np.float64)
    h0 = h0 - (h0 @ u) * u
    h0 /= np.linalg.norm(h0)
    h1 = np.cross(u, h0)
    if radius is None:
        heading = np.zeros_like(t)
        pos = speed * t[:, None] * h0
    else:
        heading = np.degrees(speed / radius * t)
        ang = np.radians(heading)
        # on a circle centred to the left of the start, moving along cos(a) h0 + sin(a) h1
        pos = radius * (np.sin(ang)[:, None] * h0 + (1.0 - np.cos(ang))[:, None] * h1)
    return pos, heading
