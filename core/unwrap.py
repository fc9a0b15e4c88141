"""Branch tracking of the swing-twist components over time (degrees), streaming and batch.

A row's components are continued as ``twist + 360 k`` and as the swing rotation vector
``phi + 360 m n`` (``n = phi / |phi|``, so the projections become ``proj * (1 + 360 m / |phi|)``)
with integer ``k``, ``m`` per row. Frame by frame (``t`` the previous frame):

- ``k += rint((twist[t] - twist) / 360)``: the twist steps a turn when it jumps by more than half
  a turn;
- ``m = sigma m + b``: ``sigma = -1`` where the swing direction reverses (``phi[t] . phi < 0``,
  the swing passed through 180 degrees), and ``b = rint((phi[t] . n - |phi|) / 360)`` where
  ``|phi[t]| + |phi| > 180`` (``b = 0`` otherwise, where no other branch can be nearer);
- re-anchoring: where ``(k, m) != 0`` and any channel of the row, computed from the continued
  components, leaves its range (``Bounds``: the joint limits, ``[-180, 180]`` at most), the
  row goes back to the principal branch, ``k = m = 0``;
- a gap longer than ``max_gap_s`` restarts every row on the principal branch.

The rule is affine in the integers between re-anchorings (``m_i = S_i sum_j S_j b_j`` with
``S`` the running product of ``sigma``), so the batch path is cumulative sums over frames, with
a short search per re-anchoring; it computes the same integers and the same elementwise
floating-point expressions as the streaming path.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from core.rotations import Components

__all__ = ["Bounds", "BranchTracker", "YawTracker", "branch_series", "solve_branches", "yaw_series"]

Float = NDArray[np.float64]
Bool = NDArray[np.bool_]
Violated = Callable[[NDArray[np.intp], Float, Float], Bool]

_FIRST_WINDOW = 256  # frames searched after a re-anchoring (doubled while none is found)


@dataclass(frozen=True, slots=True)
class Bounds:
    """The component channels of ``n_rows`` rows and their ranges.

    Channel ``c`` of row ``row[c]``: ``theta = w[c] . (twist, proj1, proj2) + offset[c]``
    (``w`` signed), in range when ``lo[c] <= theta <= hi[c]`` (degrees).
    """

    row: NDArray[np.intp]  # [C]
    w: Float  # [C, 3]
    offset: Float  # [C]
    lo: Float  # [C]
    hi: Float  # [C]
    n_rows: int

    def values(self, channels: NDArray[np.intp] | slice, twist: Float, proj: Float) -> Float:
        """``theta [..., C']`` of ``channels`` from each one's row components ``twist [..., C']``,
        ``proj [..., C', 2]`` (elementwise, so every caller rounds the same way)."""
        w = self.w[channels]
        out: Float = (w[:, 0] * twist + w[:, 1] * proj[..., 0]) + w[:, 2] * proj[..., 1]
        return out + self.offset[channels]

    def out_of_range(self, channels: NDArray[np.intp] | slice, theta: Float) -> Bool:
        out: Bool = (theta < self.lo[channels]) | (theta > self.hi[channels])
        return out

    def violated(self, twist: Float, proj: Float) -> Bool:
        """Rows ``[N]`` with a channel out of range, from one frame's ``twist [N]``, ``proj [N, 2]``."""
        theta = self.values(slice(None), twist[self.row], proj[self.row])
        bad = self.out_of_range(slice(None), theta)
        out: Bool = np.bincount(self.row, weights=bad, minlength=self.n_rows) > 0
        return out

    def row_check(self, r: int, twist: Float, proj: Float, angle: Float) -> Violated:
        """``violated(frames, k, m)`` for row ``r`` over one series' ``[T]`` components."""
        channels = np.flatnonzero(self.row == r)

        def violated(frames: NDArray[np.intp], k: Float, m: Float) -> Bool:
            tw = continued_twist(twist[frames], k)[:, None]
            pr = continued_proj(proj[frames], angle[frames], m)[:, None, :]
            bad = self.out_of_range(channels, self.values(channels, tw, pr))
            out: Bool = np.any(bad, axis=1)
            return out

        return violated


def continued_twist(twist: Float, k: Float) -> Float:
    out: Float = twist + 360.0 * k
    return out


def continued_proj(proj: Float, angle: Float, m: Float) -> Float:
    """Projections ``[..., 2]`` of the swing continued ``m`` turns along its direction."""
    safe = np.where(angle > 1e-9, angle, 1.0)
    out: Float = proj + (360.0 * m / safe)[..., None] * proj
    return out


def _dot(a: Float, b: Float) -> Float:
    out: Float = (a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1]) + a[..., 2] * b[..., 2]
    return out


def _swing_step(prev_swing: Float, prev_angle: Float, swing: Float, angle: Float) -> tuple[Float, Float]:
    """``(sigma, b)`` of the swing rule from the previous principal swing to this one."""
    dot = _dot(prev_swing, swing)
    safe = np.where(angle > 1e-9, angle, 1.0)
    b = np.where(prev_angle + angle > 180.0, np.rint((dot / safe - angle) / 360.0), 0.0)
    sigma = np.where(dot < 0.0, -1.0, 1.0)
    return sigma, b


class BranchTracker:
    """The streaming rule: one ``update`` per valid frame, in time order."""

    def __init__(self, max_gap_s: float, bounds: Bounds) -> None:
        self.max_gap_s = max_gap_s
        self.bounds = bounds
        self.last_t = -math.inf
        n = bounds.n_rows
        self.k, self.m = np.zeros(n), np.zeros(n)
        self.twist, self.swing, self.angle = np.zeros(n), np.zeros((n, 3)), np.zeros(n)
        self.off_principal = False

    def update(self, t: float, c: Components) -> tuple[Float, Float]:
        """Continued ``(twist [N], proj [N, 2])`` of this frame's principal components."""
        if t - self.last_t > self.max_gap_s:
            k, m = np.zeros_like(c.twist), np.zeros_like(c.twist)
        else:
            k = self.k + np.rint((self.twist - c.twist) / 360.0)
            m = self.m
            if self.off_principal or (self.angle + c.angle).max() > 180.0:
                sigma, b = _swing_step(self.swing, self.angle, c.swing, c.angle)
                m = sigma * m + b
            off = (k != 0.0) | (m != 0.0)
            if off.any():
                bad = off & self.bounds.violated(continued_twist(c.twist, k),
                                                 continued_proj(c.proj, c.angle, m))
                if bad.any():
                    k, m = np.where(bad, 0.0, k), np.where(bad, 0.0, m)
        self.last_t, self.twist, self.swing, self.angle = t, c.twist, c.swing, c.angle
        self.k, self.m = k, m
        self.off_principal = bool(k.any() or m.any())
        if not self.off_principal:
            return c.twist, c.proj
        return continued_twist(c.twist, k), continued_proj(c.proj, c.angle, m)


def branch_series(t: Float, c: Components, bounds: Bounds, max_gap_s: float) -> tuple[Float, Float]:
    """``BranchTracker.update`` over a series of valid frames ``[T, N]``, vectorised."""
    T = len(t)
    restart = np.diff(t, prepend=-np.inf) > max_gap_s
    d = np.zeros_like(c.twist)
    d[1:] = np.rint((c.twist[:-1] - c.twist[1:]) / 360.0)
    sigma, b = np.ones_like(c.twist), np.zeros_like(c.twist)
    if T > 1 and (c.angle[:-1] + c.angle[1:]).max() > 180.0:
        sigma[1:], b[1:] = _swing_step(c.swing[:-1], c.angle[:-1], c.swing[1:], c.angle[1:])
    d[restart], b[restart] = 0.0, 0.0
    twist, proj = c.twist, c.proj
    for r in np.flatnonzero(d.any(axis=0) | b.any(axis=0)).tolist():
        check = bounds.row_check(r, c.twist[:, r], c.proj[:, r], c.angle[:, r])
        k, m = solve_branches(d[:, r], sigma[:, r], b[:, r], restart, check)
        if k.any() or m.any():
            if twist is c.twist:
                twist, proj = c.twist.copy(), c.proj.copy()
            twist[:, r] = continued_twist(c.twist[:, r], k)
            proj[:, r] = continued_proj(c.proj[:, r], c.angle[:, r], m)
    return twist, proj


def solve_branches(d: Float, sigma: Float, b: Float, restart: Bool,
                   violated: Violated) -> tuple[Float, Float]:
    """The integers ``(k [T], m [T])`` of one row under the rule above.

    ``d``, ``sigma``, ``b``: the per-frame twist step and swing rule (frame 0 and restarts:
    ignored); ``restart``: frames that start on the principal branch (frame 0 must be one);
    ``violated(frames, k, m)``: whether those frames' channels leave their range with those
    integers. On the principal branch only the frames where ``d`` or ``b`` is nonzero can
    leave it (checked all at once); off it, ``k`` and ``m`` are cumulative sums, searched in
    growing windows for the frame that re-anchors or returns to the principal branch.
    """
    T = len(d)
    k, m = np.zeros(T), np.zeros(T)
    D: Float = np.cumsum(d)
    S: Float = np.cumprod(sigma, dtype=np.float64)
    U: Float = np.cumsum(S * b)
    events = np.flatnonzero(((d != 0.0) | (b != 0.0)) & ~restart)
    if not events.size:
        return k, m
    leaves = violated(events, d[events], b[events])  # from the principal branch: k = d, m = b
    frames, bad = events.tolist(), leaves.tolist()
    i, n = 0, len(frames)
    while i < n:
        e = frames[i]
        if bad[i]:  # re-anchored at once
            i += 1
            continue
        k[e], m[e] = d[e], b[e]
        back = _follow(k, m, D, S, U, restart, violated, e)
        i = int(np.searchsorted(events, back, side="right"))
    return k, m


def _follow(k: Float, m: Float, D: Float, S: Float, U: Float, restart: Bool, violated: Violated,
            pos: int) -> int:
    """Fill ``k``, ``m`` after ``pos`` (off the principal branch there) up to the first frame
    back on it (re-anchored, restarted or returned); that frame, or the last one."""
    T, width = len(k), _FIRST_WINDOW
    k_pos, m_pos = float(k[pos]), float(m[pos])
    while pos < T - 1:
        lo, hi = pos + 1, min(T, pos + 1 + width)
        kk = k_pos + (D[lo:hi] - D[pos])
        mm = S[lo:hi] * (S[pos] * m_pos + (U[lo:hi] - U[pos]))
        on = restart[lo:hi] | ((kk == 0.0) & (mm == 0.0))
        stop = int(np.argmax(on)) if on.any() else hi - lo
        off = np.flatnonzero(~on[:stop])
        if off.size:
            bad = violated(lo + off, kk[off], mm[off])
            if bad.any():
                stop = int(off[np.argmax(bad)])
        k[lo : lo + stop], m[lo : lo + stop] = kk[:stop], mm[:stop]
        if stop < hi - lo:
            return lo + stop  # stays 0: back on the principal branch
        pos, k_pos, m_pos, width = hi - 1, float(kk[-1]), float(mm[-1]), 2 * width
    return T - 1


class YawTracker:
    """Continuity of a scalar angle (the pelvis-rotation surrogate): ``yaw + 360 k``, with
    ``theta = sign * (yaw + 360 k) + offset`` kept in ``[lo, hi]`` by re-anchoring to ``k = 0``;
    restarts after an undefined value (NaN) or a gap longer than ``max_gap_s``."""

    __slots__ = ("hi", "k", "last_t", "lo", "max_gap_s", "offset", "raw", "sign")

    def __init__(self, max_gap_s: float, sign: float, offset: float, bounds: tuple[float, float]) -> None:
        self.max_gap_s, self.sign, self.offset = max_gap_s, sign, offset
        self.lo, self.hi = bounds
        self.last_t = -math.inf
        self.raw = math.nan
        self.k = 0.0

    def update(self, t: float, yaw: float) -> float:
        """``theta`` of this frame's yaw (degrees), NaN where the yaw is undefined."""
        if math.isnan(yaw):
            self.raw = math.nan
            return yaw
        if math.isnan(self.raw) or t - self.last_t > self.max_gap_s:
            self.k = 0.0
        else:
            self.k += float(np.rint((self.raw - yaw) / 360.0))
            if self.k != 0.0:
                theta = self.sign * (yaw + 360.0 * self.k) + self.offset
                if theta < self.lo or theta > self.hi:
                    self.k = 0.0
        self.last_t, self.raw = t, yaw
        return self.sign * (yaw + 360.0 * self.k) + self.offset


def yaw_series(t: Float, yaw: Float, max_gap_s: float, sign: float, offset: float,
               bounds: tuple[float, float]) -> Float:
    """``YawTracker.update`` over a series, vectorised: ``theta [T]``."""
    lo, hi = bounds
    defined = ~np.isnan(yaw)
    close = np.diff(t, prepend=-np.inf) <= max_gap_s
    go_on = defined & np.concatenate(([False], defined[:-1])) & close
    d = np.zeros_like(yaw)
    d[1:] = np.where(go_on[1:], np.rint((yaw[:-1] - yaw[1:]) / 360.0), 0.0)

    def violated(frames: NDArray[np.intp], k: Float, m: Float) -> Bool:
        theta = sign * (yaw[frames] + 360.0 * k) + offset
        out: Bool = (theta < lo) | (theta > hi)
        return out

    k = np.zeros_like(yaw)
    if d.any():
        k, _ = solve_branches(d, np.ones_like(yaw), np.zeros_like(yaw), ~go_on, violated)
    out: Float = sign * (yaw + 360.0 * k) + offset
    return out
