"""Joint motions in parent coordinates and their components, from a recording without a table;
the (joint, side) row and output-channel naming the fit shares."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import numpy as np
from numpy.typing import NDArray

from core.calibration.trials import Trial
from core.io.recording import Recording
from core.pelvis import HeadingRemoval
from core.rotations import (
    check_rotation_matrices,
    check_unit_vector,
    inspect_rotations,
    orthonormalize,
    swing_twist,
)
from core.tables import (
    JointSpec,
    Side,
    Skeleton,
    Table,
)

Float = NDArray[np.float64]
Index = NDArray[np.intp]
Row = tuple[str, Side]

_EYE = np.eye(3)


def map_joints(template: Table, skeleton: Skeleton) -> tuple[JointSpec, ...]:
    """The template's joints with segment names mapped to ``skeleton``'s through the roles."""
    role_of = {seg: role for role, seg in template.skeleton.roles.items()}

    def rename(name: str | None) -> str | None:
        if name is None:
            return None
        if name not in role_of:
            raise ValueError(f"template {template.id!r}: segment {name!r} has no role in the "
                             f"{template.body_model} skeleton")
        return skeleton.roles[role_of[name]]

    out = []
    for joint in template.joints:
        parent = {s: rename(joint.parent[s]) for s in joint.sides}
        child = {s: str(rename(joint.child[s])) for s in joint.sides}
        out.append(replace(joint, parent=parent, child=child))
    return tuple(out)


def joint_motions(recording: Recording, skeleton: Skeleton,
                  joints: Sequence[JointSpec]) -> dict[Row, Float]:
    """Per (joint, side) the motion ``R_motion [T, 3, 3]`` in parent coordinates, no table needed.

    ``R_local = R_P^T R_C``, ``R_motion = R_local R_rest_local^T``; the root (parent None): its
    world rotation with the heading removed, in the rest pelvis frame (``HeadingRemoval``, as
    the extractor does). ``joints`` name ``skeleton``'s segments (``map_joints``). Frames where a
    needed segment is not a rotation are NaN; near-rotations are re-orthonormalised. Raises
    ``ValueError`` naming the missing segment(s) or a missing rest pose.
    """
    index = {name: i for i, name in enumerate(recording.segments)}
    missing: dict[str, list[str]] = {}
    for joint in joints:
        for side in joint.sides:
            for seg in (joint.parent[side], joint.child[side]):
                if seg is not None and seg not in index:
                    missing.setdefault(seg, []).append(joint.name if side is None else f"{joint.name}_{side}")
    if missing:
        what = "; ".join(f"{seg} (needed by {', '.join(sorted(set(by)))})" for seg, by in missing.items())
        raise ValueError(f"recording lacks segment(s) {what}; it has {list(recording.segments)}")
    J = len(recording.segments)
    if recording.rest is not None:
        rest = check_rotation_matrices(recording.rest, name="rest")
    elif skeleton.rest_pose == "identity":
        rest = np.broadcast_to(_EYE, (J, 3, 3))
    else:
        raise ValueError(f"the {skeleton.body_model} skeleton needs the rest pose from the stream "
                         "and the recording has none")
    up = check_unit_vector(skeleton.up if recording.up is None else recording.up, name="up", tol=1e-3)
    needed = sorted({index[s] for j in joints for side in j.sides
                     for s in (j.parent[side], j.child[side]) if s is not None})
    R = np.array(recording.R[:, needed], dtype=np.float64)
    report = inspect_rotations(R)
    if report.near.any():
        R[report.near] = orthonormalize(R[report.near])
    bad = report.bad.any(axis=1)
    if bad.any():
        R[bad] = _EYE
    col = {seg_i: k for k, seg_i in enumerate(needed)}
    out: dict[Row, Float] = {}
    for joint in joints:
        for side in joint.sides:
            c = index[joint.child[side]]
            p_name = joint.parent[side]
            Rc = R[:, col[c]]
            if p_name is None:
                M = HeadingRemoval(up, rest[c].T @ up)(Rc)
            else:
                p = index[p_name]
                rest_local = rest[p].T @ rest[c]
                M = np.swapaxes(R[:, col[p]], -1, -2) @ Rc @ rest_local.T
            M[bad] = np.nan
            out[(joint.name, side)] = M
    return out


def joint_components_about(M: Float, e1: Float, e2: Float, e3: Float) -> Float:
    """Components ``[..., 3]`` in degrees (twist about ``e1``, swing . ``e2``, swing . ``e3``)
    of motions ``M [..., 3, 3]``, as the extractor computes them (not unwrapped)."""
    twist, swing = swing_twist(M, e1)
    out: Float = np.degrees(np.stack([twist, swing @ e2, swing @ e3], axis=-1))
    return out




def _out_name(base: str, side: Side) -> str:
    return base if side is None else f"{base}_{side}"


def _trial_label(trial: Trial) -> str:
    return str(trial.spec.id)


def _principal_components(M: Float) -> Float:
    return joint_components_about(M, _EYE[0], _EYE[1], _EYE[2])


def _unwrap_twist(c: Float, trial: Index) -> Float:
    """Twist column unwrapped (period 360 degrees) within each trial's run of frames."""
    out = c.copy()
    if len(c) == 0:
        return out
    starts = np.flatnonzero(np.diff(trial, prepend=trial[0] - 1))
    ends = np.append(starts[1:], len(c))
    for s, e in zip(starts.tolist(), ends.tolist(), strict=True):
        out[s:e, 0] = np.unwrap(c[s:e, 0], period=360.0)
    return out
