"""Phases 1-2 machinery: a side's subsampled motions decomposed about candidate axes
(``_SearchSide``) and the coarse-to-fine search of a twist axis's tilt (``_TiltSearch``)."""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence

import numpy as np
from numpy.typing import NDArray

from core.calibration.fitting.motions import _EYE
from core.calibration.fitting.ridge import _Moments
from core.calibration.fitting.settings import FitSettings
from core.rotations import (
    matrix_from_axis_angle,
)

Float = NDArray[np.float64]


class _SearchSide:
    """One side's subsampled motions, prepared for repeated decomposition about trial axes,
    and its references ``Y [n, K]`` (one column per fitted channel)."""

    def __init__(self, M: Float, Y: Float) -> None:
        n = len(M)
        self.n = n
        self.rows = np.ascontiguousarray(M).reshape(3 * n, 3)  # R @ e = (rows @ e).reshape(n, 3)
        self.skew = np.stack([M[:, 2, 1] - M[:, 1, 2], M[:, 0, 2] - M[:, 2, 0],
                              M[:, 1, 0] - M[:, 0, 1]], axis=-1)  # 4 w v
        self.tr1 = 1.0 + np.trace(M, axis1=1, axis2=2)  # 4 w^2
        self.Y = Y

    def components(self, e1: Float, p: Float, q: Float) -> Float:
        """``[n, 3]`` degrees about ``e1`` with the swing projected on ``p, q`` (orthonormal,
        perpendicular to ``e1``): the closed form of ``swing_twist`` (no half-turns here)."""
        Re = (self.rows @ e1).reshape(self.n, 3)
        proj = Re @ np.stack([e1, _cross(p, e1), _cross(q, e1)], axis=-1)  # (e1 x Re) . p, q
        cp, cq = proj[:, 1], proj[:, 2]
        s = np.hypot(cp, cq)
        factor = np.arctan2(s, proj[:, 0]) / np.maximum(s, 1e-300)
        out = np.empty((self.n, 3))
        out[:, 0] = 2.0 * np.arctan2(self.skew @ e1, self.tr1)
        out[:, 1] = cp * factor
        out[:, 2] = cq * factor
        out *= 180.0 / math.pi
        return out

    def gram(self, C: Float) -> Float:
        """Gram matrix of ``[1, c0, c1, c2, Y]``."""
        A = np.empty((self.n, 4 + self.Y.shape[1]))
        A[:, 0] = 1.0
        A[:, 1:4] = C
        A[:, 4:] = self.Y
        out: Float = A.T @ A
        return out


def _channel_moments(grams: Sequence[Float], k: int, signs: Sequence[float]) -> _Moments:
    """Moments of channel ``k`` pooled over sides, the side sign multiplied into ``c``."""
    ix = np.array([0, 1, 2, 3, 4 + k])
    G = np.zeros((5, 5))
    for g, s in zip(grams, signs, strict=True):
        d = np.array([1.0, s, s, s, 1.0])
        G += g[np.ix_(ix, ix)] * np.outer(d, d)
    return _Moments(G)



def _tilted(e: Float, omega: Float) -> Float:
    """``e`` rotated by the rotation vector ``omega`` (radians)."""
    angle = float(np.linalg.norm(omega))
    if angle == 0.0:
        return e.copy()
    out: Float = matrix_from_axis_angle(omega / angle, angle) @ e
    return out


def _cross(a: Float, b: Float) -> Float:
    """``a x b`` of two 3-vectors (``np.cross`` costs tens of microseconds on these)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _perp_basis(e: Float) -> tuple[Float, Float]:
    k = int(np.argmin(np.abs(e)))
    u = _cross(e, _EYE[k])
    u /= np.linalg.norm(u)
    return u, _cross(e, u)


class _TiltSearch:
    """Coarse-to-fine search of the tilt of ``e1_0`` (a rotation vector perpendicular to it,
    length at most ``max_tilt_deg``) minimising ``cost(e1)``: a 7 x 7 grid over the disc on
    construction, then ``refine`` halves the step around the best point down to
    ``tilt_step_deg``; ``result`` keeps the smallest tilt within ``tilt_tolerance`` of the
    best cost."""

    def __init__(self, e1_0: Float, cost: Callable[[Float], float], settings: FitSettings) -> None:
        self.e1_0 = e1_0
        self.u, self.v = _perp_basis(e1_0)
        self.cost_of = cost
        self.settings = settings
        self.max_tilt = math.radians(settings.max_tilt_deg)
        self.cache: dict[tuple[int, int], tuple[float, float, float]] = {}
        self.best = (0.0, 0.0)
        self.best_cost = self._cost(0.0, 0.0)
        self.step = self.max_tilt / 3.0
        if self.max_tilt > 0:
            for i, j in itertools.product(range(-3, 4), repeat=2):
                self._try(i * self.step, j * self.step)

    def _axis(self, a: float, b: float) -> Float:
        return _tilted(self.e1_0, a * self.u + b * self.v)

    def _cost(self, a: float, b: float) -> float:
        key = (round(a * 1e9), round(b * 1e9))
        if key not in self.cache:
            self.cache[key] = (a, b, self.cost_of(self._axis(a, b)))
        return self.cache[key][2]

    def _try(self, a: float, b: float) -> None:
        if math.hypot(a, b) <= self.max_tilt * (1 + 1e-9):
            c = self._cost(a, b)
            if c < self.best_cost:
                self.best, self.best_cost = (a, b), c

    def refine(self) -> None:
        fine = math.radians(self.settings.tilt_step_deg)
        while self.max_tilt > 0 and self.step > fine:
            self.step /= 2.0
            centre = self.best
            for i, j in itertools.product((-1, 0, 1), repeat=2):
                self._try(centre[0] + i * self.step, centre[1] + j * self.step)

    def result(self) -> tuple[Float, float, float]:
        """``(e1, tilt in degrees, cost)``: a tilt must pay for itself."""
        limit = self.best_cost * (1.0 + self.settings.tilt_tolerance)
        a, b, c = min((p for p in self.cache.values() if p[2] <= limit), key=lambda p: math.hypot(p[0], p[1]))
        return self._axis(a, b), math.degrees(math.hypot(a, b)), c
