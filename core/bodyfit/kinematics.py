"""Forward kinematics of the fitted skeleton and its analytic Jacobian.

The pose vector ``x [N_DOF]`` is: root rotation increment (a rotation vector in the camera
frame, applied on the left of ``R_root``; zero after each solver step), root translation
(camera frame, metres), then the joint angles of ``skeleton.DOFS`` (radians). Conventions are
in ``core.bodyfit.skeleton``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from core.bodyfit.skeleton import DOFS, MARKERS, N_DOF, PARENT, SEGMENTS, BodyShape

__all__ = ["Kinematics", "Posed", "elementary", "rotvec_to_matrix"]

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
    """Forward kinematics for one ``BodyShape`` (rebuild it when the shape changes)."""

    def __init__(self, shape: BodyShape) -> None:
        self.shape = shape
        self._offsets = shape.joint_offsets()
        self._marker_offsets = shape.marker_offsets()
        self._marker_segment = np.array([seg for _, seg, _ in MARKERS])
        self._dofs_of = [[k for k, d in enumerate(DOFS) if d.segment == s] for s in range(len(SEGMENTS))]
        # moves[m, k]: DOF k (pose-vector index) moves marker m
        desc = np.zeros((len(SEGMENTS), len(SEGMENTS)), dtype=bool)  # desc[a, b]: b is a or below a
        for b in range(len(SEGMENTS)):
            a = b
            while a >= 0:
                desc[a, b] = True
                a = PARENT[a]
        moves = np.ones((len(MARKERS), N_DOF), dtype=bool)
        for k, d in enumerate(DOFS):
            moves[:, 6 + k] = desc[d.segment, self._marker_segment]
        self._moves = moves

    def pose(self, R_root: Float, t_root: Float, q: Float) -> Posed:
        """Evaluate the skeleton at root rotation ``R_root`` (seg2cam), translation ``t_root``
        (m) and joint angles ``q [len(DOFS)]`` (rad); the root increment is taken as zero."""
        n = len(SEGMENTS)
        R = np.empty((n, 3, 3))
        origin = np.empty((n, 3))
        axes = np.empty((N_DOF, 3))
        centres = np.empty((N_DOF, 3))
        axes[:3] = _EYE
        centres[:3] = t_root
        for s in range(n):
            p = PARENT[s]
            if p < 0:
                Rs, o = R_root, t_root
            else:
                Rs, o = R[p], origin[p] + R[p] @ self._offsets[s]
            for k in self._dofs_of[s]:
                a = DOFS[k].axis
                axes[6 + k] = Rs[:, a]
                centres[6 + k] = o
                Rs = Rs @ elementary(a, q[k])
            R[s], origin[s] = Rs, o
        markers = origin[self._marker_segment] + np.einsum(
            "mij,mj->mi", R[self._marker_segment], self._marker_offsets)
        lever = markers[:, None, :] - centres[None, :, :]  # [M, N, 3]
        J = np.cross(np.broadcast_to(axes, lever.shape), lever)
        J[:, 3:6, :] = _EYE
        J *= self._moves[:, :, None]
        return Posed(R=R, origin=origin, markers=markers, J=np.ascontiguousarray(J.transpose(0, 2, 1)))
