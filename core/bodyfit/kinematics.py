"""Forward kinematics of the fitted skeleton and its analytic Jacobian.

The pose vector ``x [N_DOF]`` is: root rotation increment (a rotation vector in the camera
frame, applied on the left of ``R_root``; zero after each solver step), root translation
(camera frame, metres), then the joint angles of ``skeleton.DOFS`` (radians). Conventions are
in ``core.bodyfit.skeleton``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from core.bodyfit.skeleton import DOFS, MARKER_CARRIERS, MARKERS, N_DOF, PARENT, SEGMENTS, BodyShape
from core.rotations import rotvec_from_matrix

__all__ = ["Kinematics", "Posed", "elementary", "matrix_to_rotvec", "rotvec_to_matrix"]

Float = NDArray[np.float64]
_EYE = np.eye(3)


def elementary(axis: int, angle: float) -> Float:
    """The rotation by ``angle`` (rad) about coordinate axis ``axis`` (0 = X, 1 = Y, 2 = Z)."""
    c, s = np.cos(angle), np.sin(angle)
    if axis == 0:
        return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    if axis == 1:
        return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotvec_to_matrix(v: Float) -> Float:
    """Rodrigues: rotation vector (rad, axis * angle) -> rotation matrix."""
    theta = float(np.sqrt(v @ v))
    if theta < 1e-12:
        return _EYE.copy()
    k = v / theta
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    out: Float = _EYE + np.sin(theta) * K + (1.0 - np.cos(theta)) * (K @ K)
    return out


def matrix_to_rotvec(R: Float) -> Float:
    """Rotation matrix -> rotation vector (rad): a scalar fast path for the solver's hot loop;
    near a half-turn, where the antisymmetric part loses the axis, ``core.rotations`` decides."""
    c = max(-1.0, min(1.0, (float(np.trace(R)) - 1.0) / 2.0))
    angle = math.acos(c)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if angle < 1e-9:
        return 0.5 * w
    s = math.sin(angle)
    if s < 1e-6:
        return np.asarray(rotvec_from_matrix(R), dtype=np.float64)
    out: Float = w * (angle / (2.0 * s))
    return out


@dataclass(frozen=True, slots=True)
class Posed:
    """One evaluated pose: segment rotations ``R [12, 3, 3]`` (seg2cam) and origins
    ``origin [12, 3]``, marker positions ``markers [M, 3]`` and their Jacobian
    ``J [M, 3, N_DOF]`` (metres per unit of each pose-vector entry)."""

    R: Float
    origin: Float
    markers: Float
    J: Float


class Kinematics:
    """Forward kinematics for one ``BodyShape`` (rebuild it when the shape changes).

    Vectorised by tree depth: the segments of one depth are posed in one batched product, so a
    pose costs a handful of numpy calls whatever the number of segments.
    """

    def __init__(self, shape: BodyShape) -> None:
        self.shape = shape
        n = len(SEGMENTS)
        self._offsets = shape.joint_offsets()
        self._marker_offsets = shape.marker_offsets()
        self._marker_segment = np.array(MARKER_CARRIERS)
        depth = [0] * n
        for s in range(1, n):
            depth[s] = depth[PARENT[s]] + 1
        self._levels = [np.array([s for s in range(n) if depth[s] == d]) for d in range(1, max(depth) + 1)]
        self._parents = [np.array([PARENT[s] for s in level]) for level in self._levels]
        # for every segment, the DOF (index into q) of its Z, X and Y rotation, or -1
        self._zxy = np.full((n, 3), -1)
        for k, d in enumerate(DOFS):
            self._zxy[d.segment, {2: 0, 0: 1, 1: 2}[d.axis]] = k
        # where each DOF's axis sits in the per-segment axis arrays
        self._dof_segment = np.array([d.segment for d in DOFS])
        self._dof_slot = np.array([{2: 0, 0: 1, 1: 2}[d.axis] for d in DOFS])
        desc = np.zeros((n, n), dtype=bool)  # desc[a, b]: b is a or below a
        for b in range(n):
            a = b
            while a >= 0:
                desc[a, b] = True
                a = PARENT[a]
        moves = np.ones((len(MARKERS), N_DOF), dtype=bool)  # moves[m, k]: entry k moves marker m
        for k, d in enumerate(DOFS):
            moves[:, 6 + k] = desc[d.segment, self._marker_segment]
        self._moves = moves.astype(np.float64)

    def _local(self, q: Float) -> tuple[Float, Float, Float]:
        """``Rz, Rx, Ry [12, 3, 3]`` of every segment's Z, X, Y angles (0 where it has none)."""
        ang = np.where(self._zxy >= 0, np.concatenate([q, [0.0]])[self._zxy], 0.0)
        c, s = np.cos(ang), np.sin(ang)
        n = len(SEGMENTS)
        Rz, Rx, Ry = np.zeros((n, 3, 3)), np.zeros((n, 3, 3)), np.zeros((n, 3, 3))
        cz, sz, cx, sx, cy, sy = c[:, 0], s[:, 0], c[:, 1], s[:, 1], c[:, 2], s[:, 2]
        Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = cz, -sz, sz, cz, 1.0
        Rx[:, 0, 0], Rx[:, 1, 1], Rx[:, 1, 2], Rx[:, 2, 1], Rx[:, 2, 2] = 1.0, cx, -sx, sx, cx
        Ry[:, 0, 0], Ry[:, 0, 2], Ry[:, 1, 1], Ry[:, 2, 0], Ry[:, 2, 2] = cy, sy, 1.0, -sy, cy
        return Rz, Rx, Ry

    def pose(self, R_root: Float, t_root: Float, q: Float) -> Posed:
        """Evaluate the skeleton at root rotation ``R_root`` (seg2cam), translation ``t_root``
        (m) and joint angles ``q [len(DOFS)]`` (rad); the root increment is taken as zero."""
        n = len(SEGMENTS)
        Rz, Rx, Ry = self._local(q)
        R = np.empty((n, 3, 3))
        origin = np.empty((n, 3))
        seg_axes = np.empty((n, 3, 3))  # [segment, slot (Z, X, Y), xyz]
        R[0], origin[0] = R_root, t_root
        for level, parents in zip(self._levels, self._parents, strict=True):
            RP = R[parents]
            A = RP @ Rz[level]
            B = A @ Rx[level]
            R[level] = B @ Ry[level]
            origin[level] = origin[parents] + np.einsum("nij,nj->ni", RP, self._offsets[level])
            seg_axes[level, 0], seg_axes[level, 1], seg_axes[level, 2] = RP[:, :, 2], A[:, :, 0], B[:, :, 1]
        # zeros, not empty: the translation DOFs' rows (3:6) are not set, and uninitialised memory
        # there overflowed in the cross products below (a RuntimeWarning now and then) before
        # ``J[:, :, 3:6]`` replaced them
        axes = np.zeros((N_DOF, 3))
        centres = np.zeros((N_DOF, 3))
        axes[:3] = _EYE
        centres[:3] = t_root
        axes[6:] = seg_axes[self._dof_segment, self._dof_slot]
        centres[6:] = origin[self._dof_segment]
        ms = self._marker_segment
        markers = origin[ms] + np.einsum("mij,mj->mi", R[ms], self._marker_offsets)
        lever = markers[:, None, :] - centres[None, :, :]  # [M, N, 3]
        a0, a1, a2 = axes[None, :, 0], axes[None, :, 1], axes[None, :, 2]
        l0, l1, l2 = lever[..., 0], lever[..., 1], lever[..., 2]
        J = np.empty((len(ms), 3, N_DOF))
        J[:, 0], J[:, 1], J[:, 2] = a1 * l2 - a2 * l1, a2 * l0 - a0 * l2, a0 * l1 - a1 * l0
        J[:, :, 3:6] = _EYE
        J *= self._moves[:, None, :]
        return Posed(R=R, origin=origin, markers=markers, J=J)
