"""The root segment: heading removal and the travel-direction surrogate for pelvis rotation.

Tilt and list. The pelvis has no parent, so its motion is taken relative to the world: with
``M = R_pelvis @ R_rest^T`` (world frame) split as ``M = H @ X``, ``H`` a rotation about the
world up axis ``u`` (the heading) and ``X`` free of heading, the part the table decomposes is
``X`` expressed in the rest pelvis frame, ``X_local = R_rest^T X R_rest``. That rotation is the
minimal one carrying the up axis as the pelvis sees it now (``R_pelvis^T u``) onto the up axis as
it saw it at rest (``R_rest^T u``), which is how ``HeadingRemoval`` computes it: no angle of
heading is needed, and a subject facing away from the camera (heading 180 degrees) is no
special case. The one singular case is a pelvis turned upside down relative to rest.

Rotation. ``pelvis_rotation`` is the pelvis heading relative to the direction of travel of the
root (centre of mass) over the ground: the signed angle from the horizontal travel direction to
the horizontal pelvis forward axis, counter-clockwise about ``u``, in degrees. The travel
velocity is the finite difference of root positions, projected on the horizontal plane and
smoothed by Brown's double exponential smoothing (time constant ``travel_time_constant_s``,
default 0.5 s), which follows a steadily turning path without lag. It is undefined (NaN) below
``min_speed_m_s`` (default 0.3 m/s), without root positions, or when the pelvis forward axis is
within about 6 degrees of vertical. Lateral sway of the root at stride frequency is only partly
smoothed out and shows in this channel: it is a surrogate, and informational.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "HeadingRemoval",
    "PelvisSpec",
    "TravelDirection",
    "relative_yaw_deg",
    "relative_yaw_deg_array",
    "travel_velocity_series",
]

Float = NDArray[np.float64]
Vec = tuple[float, float, float]

# Levi-Civita symbol: skew(v) = -EPS . v
_EPS = np.zeros((3, 3, 3))
_EPS[0, 1, 2] = _EPS[1, 2, 0] = _EPS[2, 0, 1] = 1.0
_EPS[0, 2, 1] = _EPS[2, 1, 0] = _EPS[1, 0, 2] = -1.0
_EYE9 = np.eye(3).reshape(9)


@dataclass(frozen=True, slots=True, kw_only=True)
class PelvisSpec:
    """Settings of the pelvis-rotation surrogate. Speeds in m/s, times in seconds."""

    min_speed_m_s: float = 0.3
    travel_time_constant_s: float = 0.5
    max_gap_s: float = 0.5

    def __post_init__(self) -> None:
        for name in ("min_speed_m_s", "travel_time_constant_s", "max_gap_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0) or (name != "min_speed_m_s" and value == 0):
                raise ValueError(f"pelvis {name}: expected a positive number, got {value!r}")


class HeadingRemoval:
    """``X_local``, the pelvis motion without heading in the rest pelvis frame, from the pelvis
    world rotation: the minimal rotation carrying ``a = R_pelvis^T u`` onto ``b = R_rest^T u``,
    ``X = (a . b) I + [a x b]x + (a x b)(a x b)^T / (1 + a . b)``. ``a x b`` and ``a . b`` are
    linear in the entries of ``R_pelvis``, so a call is one small matrix product.

    Args:
        up: the world up axis ``u`` ``[3]`` (unit).
        rest_up_local: ``R_rest^T u`` ``[3]`` (unit).

    ``__call__(R_pelvis [..., 3, 3]) -> X_local [..., 3, 3]``; NaN where the pelvis is within
    about 0.003 degrees of upside down relative to rest.
    """

    def __init__(self, up: Float, rest_up_local: Float) -> None:
        u = np.asarray(up, dtype=np.float64)
        b = np.asarray(rest_up_local, dtype=np.float64)
        to_a = np.einsum("ji,k->ikj", np.eye(3), u).reshape(3, 9)  # a_i = sum_j R[j, i] u_j
        skew_b = -np.einsum("ijk,k->ij", _EPS, b)  # [b]x
        self._linear = np.vstack([-skew_b @ to_a, b @ to_a])  # rows: a x b (3), a . b
        self._skew = -_EPS.reshape(9, 3)  # vec([v]x) = skew @ v

    def __call__(self, R_pelvis: Float) -> Float:
        if R_pelvis.ndim == 2:
            return self._one(R_pelvis)
        w = R_pelvis.reshape((*R_pelvis.shape[:-2], 9)) @ self._linear.T
        v, c = w[..., :3], w[..., 3:]
        denom = c + 1.0
        if not (denom > 1e-9).all():
            denom = np.where(denom > 1e-9, denom, np.nan)
        outer = (v[..., :, None] * v[..., None, :]).reshape((*v.shape[:-1], 9))
        x9 = c * _EYE9 + v @ self._skew.T + outer / denom
        out: Float = x9.reshape((*x9.shape[:-1], 3, 3))
        return out


    def _one(self, R_pelvis: Float) -> Float:
        """The same formula for one matrix, in scalar arithmetic (the streaming hot path)."""
        v0, v1, v2, c = (self._linear @ R_pelvis.reshape(9)).tolist()
        if not c + 1.0 > 1e-9:
            return np.full((3, 3), np.nan)
        k = 1.0 / (1.0 + c)
        a, b, d = v0 * k, v1 * k, v2 * k
        return np.array([[c + v0 * a, v0 * b - v2, v0 * d + v1],
                         [v1 * a + v2, c + v1 * b, v1 * d - v0],
                         [v2 * a - v1, v2 * b + v0, c + v2 * d]])


class TravelDirection:
    """Smoothed horizontal travel velocity of the root, from positions over time.

    Call ``update(t, root)`` once per accepted frame; it returns the smoothed horizontal
    velocity (m/s, world frame) or None while it is not yet known. A missing root or a gap
    longer than ``max_gap_s`` restarts the estimate.
    """

    __slots__ = ("_e1", "_e2", "_last_p", "_last_t", "spec", "up")

    def __init__(self, spec: PelvisSpec, up: Vec) -> None:
        self.spec = spec
        self.up = up
        self.reset()

    def reset(self) -> None:
        self._last_t: float | None = None
        self._last_p: Vec | None = None
        self._e1: Vec | None = None
        self._e2: Vec = (0.0, 0.0, 0.0)

    def update(self, t: float, root: Vec | None) -> Vec | None:
        if root is None:
            self.reset()
            return None
        last_t, last_p = self._last_t, self._last_p
        self._last_t, self._last_p = t, root
        dt = math.inf if last_t is None else t - last_t
        if last_p is None or not 0.0 < dt <= self.spec.max_gap_s:
            self._e1 = None
            return None
        ux, uy, uz = self.up
        vx, vy, vz = ((root[0] - last_p[0]) / dt, (root[1] - last_p[1]) / dt,
                      (root[2] - last_p[2]) / dt)
        vu = vx * ux + vy * uy + vz * uz
        v = (vx - vu * ux, vy - vu * uy, vz - vu * uz)
        if self._e1 is None:
            self._e1 = self._e2 = v
        else:
            a = 1.0 - math.exp(-dt / self.spec.travel_time_constant_s)
            p, q = self._e1, self._e2
            e1 = (p[0] + a * (v[0] - p[0]), p[1] + a * (v[1] - p[1]), p[2] + a * (v[2] - p[2]))
            e2 = (q[0] + a * (e1[0] - q[0]), q[1] + a * (e1[1] - q[1]), q[2] + a * (e1[2] - q[2]))
            self._e1, self._e2 = e1, e2
        e1, e2 = self._e1, self._e2
        return (2.0 * e1[0] - e2[0], 2.0 * e1[1] - e2[1], 2.0 * e1[2] - e2[2])


def travel_velocity_series(t: Float, root: Float, spec: PelvisSpec, up: Vec) -> Float:
    """``TravelDirection.update`` over a series ``t [T]``, ``root [T, 3]`` (NaN rows: no root):
    the smoothed horizontal velocity ``[T, 3]``, NaN where unknown. Vectorised: each EMA of
    Brown's smoother is the recursion ``y_i = a_i y_(i-1) + b_i``, solved by a scan."""
    n = len(t)
    u = np.asarray(up, dtype=np.float64)
    ok = np.asarray(np.isfinite(root).all(axis=1))
    dt = np.diff(t, prepend=-np.inf)
    has_v = ok & np.concatenate(([False], ok[:-1])) & (dt <= spec.max_gap_s)
    with np.errstate(invalid="ignore", divide="ignore"):
        v = np.diff(root, axis=0, prepend=np.full((1, 3), np.nan)) / dt[:, None]
    v = v - (v @ u)[:, None] * u
    start = has_v & ~np.concatenate(([False], has_v[:-1]))
    with np.errstate(invalid="ignore", over="ignore"):
        alpha = np.where(start, 1.0, 1.0 - np.exp(-dt / spec.travel_time_constant_s))
    alpha = np.where(has_v, alpha, 0.0)
    keep = np.where(has_v & ~start, 1.0 - alpha, 0.0)
    v = np.where(has_v[:, None], v, 0.0)
    e1 = _linear_scan(keep, alpha[:, None] * v)
    e2 = _linear_scan(keep, alpha[:, None] * e1)
    out: Float = np.where(has_v[:, None], 2.0 * e1 - e2, np.nan) if n else np.zeros((0, 3))
    return out


def _linear_scan(a: Float, b: Float) -> Float:
    """``y_i = a_i y_(i-1) + b_i`` with ``y_(-1) = 0`` for ``a [T]``, ``b [T, D]``, by doubling:
    log2(T) passes composing the affine steps ``(a, b)``; no division, so zeros in ``a``
    (restarts) are fine."""
    A, B = a.copy(), b.copy()
    shift = 1
    while shift < len(A):
        B[shift:] = A[shift:, None] * B[:-shift] + B[shift:]
        A[shift:] = A[shift:] * A[:-shift]
        shift *= 2
    return B


def relative_yaw_deg_array(forward: Float, velocity: Float, up: Vec, min_speed: float) -> Float:
    """``relative_yaw_deg`` over arrays ``forward [T, 3]``, ``velocity [T, 3]`` (NaN rows: unknown),
    term for term the same arithmetic."""
    ux, uy, uz = up
    fu = forward[:, 0] * ux + forward[:, 1] * uy + forward[:, 2] * uz
    fx, fy, fz = forward[:, 0] - fu * ux, forward[:, 1] - fu * uy, forward[:, 2] - fu * uz
    vx, vy, vz = velocity[:, 0], velocity[:, 1], velocity[:, 2]
    speed = np.sqrt(vx**2 + vy**2 + vz**2)
    cx, cy, cz = vy * fz - vz * fy, vz * fx - vx * fz, vx * fy - vy * fx
    yaw: Float = np.degrees(np.arctan2(cx * ux + cy * uy + cz * uz, vx * fx + vy * fy + vz * fz))
    undefined = ~(speed >= min_speed) | (speed == 0.0) | (fx * fx + fy * fy + fz * fz < 0.01)
    yaw[undefined] = np.nan
    return yaw


def relative_yaw_deg(forward: Vec, velocity: Vec | None, up: Vec, min_speed: float) -> float:
    """Signed angle (degrees, (-180, 180]) from the travel direction to the pelvis forward
    axis, both projected on the horizontal plane, counter-clockwise about ``up``.

    NaN when the velocity is unknown or slower than ``min_speed``, or when the forward axis is
    within about 6 degrees of vertical.
    """
    if velocity is None:
        return math.nan
    speed = math.sqrt(velocity[0] ** 2 + velocity[1] ** 2 + velocity[2] ** 2)
    if speed < min_speed or speed == 0.0:
        return math.nan
    ux, uy, uz = up
    fu = forward[0] * ux + forward[1] * uy + forward[2] * uz
    fx, fy, fz = forward[0] - fu * ux, forward[1] - fu * uy, forward[2] - fu * uz
    if fx * fx + fy * fy + fz * fz < 0.01:
        return math.nan
    vx, vy, vz = velocity
    cx, cy, cz = vy * fz - vz * fy, vz * fx - vx * fz, vx * fy - vy * fx  # v x f
    sin_part = cx * ux + cy * uy + cz * uz
    cos_part = vx * fx + vy * fy + vz * fz
    return math.degrees(math.atan2(sin_part, cos_part))
