"""Phase 3: ridge regression with a free intercept on standardised components, and the
choice of its penalty by cross-validation over subjects (sufficient statistics, ``_Moments``)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from core.calibration.fitting.settings import Scale

Float = NDArray[np.float64]

#: A component with a standard deviation below this (degrees) carries no information (for
#: instance the twist about the up axis of the heading-free pelvis) and gets weight 0.
_FLAT_STD_DEG = 1e-6


@dataclass(frozen=True, slots=True)
class RidgeFit:
    """``y ~ intercept + X @ weights``; ``lam`` the penalty on the standardised weights."""

    weights: Float
    intercept: float
    lam: float


class _Moments:
    """Sufficient statistics of ``(X [n, p], y [n])``: the Gram matrix of ``[1, X, y]``
    (``[p + 2, p + 2]``), so folds and sides combine by addition and subtraction."""

    __slots__ = ("G",)

    def __init__(self, G: Float) -> None:
        self.G = G

    @staticmethod
    def of(X: Float, y: Float) -> _Moments:
        A = np.empty((len(y), X.shape[1] + 2))
        A[:, 0] = 1.0
        A[:, 1:-1] = X
        A[:, -1] = y
        return _Moments(A.T @ A)

    @property
    def n(self) -> float:
        return float(self.G[0, 0])

    def __sub__(self, o: _Moments) -> _Moments:
        return _Moments(self.G - o.G)

    def solve(self, lam: float, scale: Scale = "target") -> tuple[Float, float]:
        """Ridge weights and intercept from these moments (see ``ridge_fit``)."""
        G, n = self.G, self.G[0, 0]
        mx, my = G[0, 1:-1] / n, G[0, -1] / n
        cxx = G[1:-1, 1:-1] / n - np.outer(mx, mx)
        cxy = G[1:-1, -1] / n - mx * my
        std = np.sqrt(np.clip(np.diag(cxx), 0.0, None))
        live = std > _FLAT_STD_DEG
        w = np.zeros(len(mx))
        if live.any():
            if scale == "column":
                s = std[live]
            else:  # the reference's standard deviation, the column RMS if it is flat
                sy = math.sqrt(max(float(G[-1, -1] / n - my * my), 0.0))
                s = np.full(int(live.sum()), sy if sy > _FLAT_STD_DEG else math.sqrt(np.mean(std[live] ** 2)))
            A = cxx[np.ix_(live, live)] / np.outer(s, s) + lam * np.eye(len(s))
            rhs = cxy[live] / s
            try:
                w_scaled = np.linalg.solve(A, rhs)
            except np.linalg.LinAlgError:
                w_scaled = np.linalg.lstsq(A, rhs, rcond=None)[0]
            w[live] = w_scaled / s
        return w, float(my - mx @ w)

    def sse(self, w: Float, a: float) -> float:
        """Sum of squared residuals of ``y - a - X w`` over these frames."""
        v = np.concatenate(([-a], -w, [1.0]))
        return float(v @ self.G @ v)


def ridge_fit(X: Float, y: Float, lam: float, *, scale: Scale = "target") -> RidgeFit:
    """Ridge regression with a free (unpenalised) intercept on standardised inputs.

    Minimises ``mean((y - a - Z w')^2) + lam |w'|^2`` with ``Z = (X - mean) / s``, ``X [n, p]``;
    returns the weights on the original columns (``w = w' / s``) and ``a``. ``scale``
    ``"target"``: one ``s`` for all columns, the standard deviation of ``y``: the penalty acts
    on the (dimensionless) weights themselves, ``lam`` relative to the channel's variance,
    so a dominant weight near 1 shrinks by about ``lam / (1 + lam)`` on any joint and a
    nearly constant component cannot carry a large weight cheaply; ``"column"``: each
    column's own standard deviation (textbook standardisation, which lets such a component
    take a large weight unpenalised, the extrapolation hazard the penalty is for). Columns
    with (near) zero variance get weight 0.
    """
    X = np.asarray(X, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    cx, cy = X.mean(axis=0), float(y.mean())
    w, a = _Moments.of(X - cx, y - cy).solve(lam, scale)
    return RidgeFit(w, float(cy + a - cx @ w), float(lam))


def select_lambda(X: Float, y: Float, groups: NDArray[Any], lambdas: Sequence[float], *,
                  folds: int = 3, seed: int = 0,
                  rule: Literal["tolerance", "min"] = "tolerance", tolerance: float = 0.01,
                  scale: Scale = "target") -> tuple[float, dict[str, Any]]:
    """Choose the ridge penalty by cross-validation over ``groups`` (e.g. subjects, ``[n]``).

    With at most ``folds`` groups each group is a fold (leave-one-group-out), otherwise the
    groups are dealt into ``folds`` folds in a seeded random order. ``rule`` ``"tolerance"``:
    the largest lambda whose held-out mean squared error (mean over folds) is at most
    ``tolerance`` (relative) above the smallest; ``"min"``: the smallest. Returns the lambda
    and a report (per-lambda CV error, fold count, rule). Fewer than two groups: no CV, the
    smallest non-zero lambda.
    """
    X = np.asarray(X, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    lams = sorted(float(v) for v in lambdas)
    uniq, inv = np.unique(np.asarray(groups), return_inverse=True)
    if len(uniq) < 2:
        nonzero = [v for v in lams if v > 0]
        lam = nonzero[0] if nonzero else lams[0]
        return lam, {"rule": "no CV (fewer than two groups)", "lambda": lam}
    if len(uniq) <= folds:
        fold_of_group = np.arange(len(uniq))
    else:
        order = np.random.default_rng(seed).permutation(len(uniq))
        fold_of_group = np.empty(len(uniq), dtype=np.intp)
        fold_of_group[order] = np.arange(len(uniq)) % folds
    fold = fold_of_group[inv]
    n_folds = int(fold.max()) + 1
    cx, cy = X.mean(axis=0), float(y.mean())
    Xc, yc = X - cx, y - cy
    total = _Moments.of(Xc, yc)
    mse = np.zeros((len(lams), n_folds))
    for f in range(n_folds):
        sel = fold == f
        held = _Moments.of(Xc[sel], yc[sel])
        train = total - held
        for i, lam in enumerate(lams):
            w, a = train.solve(lam, scale)
            mse[i, f] = held.sse(w, a) / held.n
    mean = mse.mean(axis=1)
    best = int(np.argmin(mean))
    chosen = best
    if rule == "tolerance":
        chosen = max(i for i in range(len(lams)) if mean[i] <= mean[best] * (1.0 + tolerance))
    report = {"rule": rule if rule == "min" else f"tolerance {tolerance:g}", "folds": n_folds,
              "lambdas": lams, "cv_mse": mean.tolist(), "lambda": lams[chosen]}
    return lams[chosen], report


def _mse(m: _Moments, lam: float, scale: Scale) -> float:
    """Mean squared residual of the ridge fit (three weights and an intercept)."""
    w, a = m.solve(lam, scale)
    return max(m.sse(w, a), 0.0) / m.n
