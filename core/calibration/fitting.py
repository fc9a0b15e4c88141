"""Fitting a calibration table to reference joint angles (paper section 2.3, three phases).

Use: ``fit_table(trials, skeleton, table_id=...)`` -> ``FitResult`` (the table, its JSON
document, the per-trial reference shifts and diagnostics); ``write_table`` saves the document;
``align_trial`` aligns a held-out trial's reference to a fitted table's predictions.

A template table (default the shipped ``soma_gemx``) supplies the joints (as roles, mapped to the
new skeleton's segment names), channel names, labels, roles, positive directions and regimes;
every component channel whose coordinate is in the reference of every trial is fitted:

0. Alignment (``settings.align``): per trial, ``core.calibration.trials.find_shift`` of the reference
   against the three principal-axis components of each flexion joint (table-free); the
   reference is then read at ``t + shift``. Frames with an invalid recording or a NaN
   reference are left out everywhere.
1. Axes and assignment (on ``search_frames`` subsampled frames): twist-axis candidates ``e1``
   are the rows of two triads in the parent frame (the root: the rest pelvis frame): the
   world's anatomical axes at rest (lateral, forward, up: from the skeleton's up axis, the
   rest pelvis's forward axis and the rest pose; the long axis of an upright bone is among
   them) and the frame's own principal axes ``x, y, z``; ``e2, e3`` are the triad's other two
   (an axis's sign only flips its component, which the side sign absorbs). Per candidate: the
   injective channel -> component assignment with the largest summed mean-over-sides ``|r|``
   (clinical channels first); per side the sign of that ``r``; the left/right sign relation
   is confirmed by the pooled phase-3 model (the other relation is taken when it fits
   better). Initial offset: mean of ``reference - sign * c``, averaged over the sides.
2. Refinement, coarse to fine within ``max_tilt_deg``: ``e1`` minimises the pooled mean
   squared residual (degrees^2, over channels and sides) of the phase-3 model (three weights
   + intercept, side sign in the input, the small penalty ``search_lambda``): a 7 x 7 grid on
   the tilt disc for every candidate, then step halving for those within 25 % of the best.
   The swing components enter that model only through the swing vector, which ``e2, e3``
   merely project, so its residual does not depend on them; ``e2`` (``e3``) is then turned
   about ``e1`` to the direction whose single component best fits its channel (largest pooled
   ``R^2`` of a 1-D linear fit: shape and amplitude), which keeps one weight dominant and the
   others small. A tilt must pay for itself: the smallest one within ``tilt_tolerance``
   (relative) of the best residual is kept. The candidate with the lowest residual wins;
   within ``candidate_tolerance`` of it, the one with the larger phase-1 ``|r|`` (small
   motions, noisy inputs: differences of a few tenths of a percent are not evidence). Both
   sides share the axes (the table's format). Hinge-like joints (knee, elbow) are ambiguous:
   a rotation about one fixed axis reads exactly as twist about it or as swing about any
   ``e1`` perpendicular to it, so only the small off-axis motion tells candidates apart.
3. Weights and offset, on all frames: ridge regression per channel with a free intercept and
   the penalty on the three weights only, on standardised components (``ridge_fit``: by
   default all three divided by the reference channel's standard deviation, so ``lambda`` is
   relative to the channel's variance and a weight near 1 shrinks by about
   ``lambda / (1 + lambda)`` on every joint), both sides pooled with the side sign multiplied
   into the input, the offset the intercept; ``lambda`` by inner cross-validation over
   subjects (``select_lambda``): the largest lambda whose held-out mean squared error is
   within ``lambda_tolerance`` (1 %) of the best one's. A single-axis joint's
   components are near-collinear, and an unpenalised fit may pick large cancelling weights that
   track well in range but blow up small extrapolations; the largest penalty at no measurable
   in-range cost removes them (the paper's rationale), where the CV minimum often would not.

The pelvis ``travel_yaw`` channel gets its sign and offset by least squares against a
``pelvis_rotation`` reference when every trial has one and root positions, otherwise the
template's. Informational raw-component channels (``knee_c1`` ...) carry unit weight on the
components no fitted channel of the joint was assigned to.

Pure computation, deterministic for a given ``settings.seed``; only ``write_table`` touches a
file. No clock: the caller passes the date in ``provenance``.
"""

from __future__ import annotations

import itertools
import json
import math
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from core.calibration.trials import ALIGN_COORDINATES, Trial, find_shift, reference_at
from core.extractor import extract_batch
from core.filters import FilterSpec
from core.io.recording import Recording
from core.pelvis import HeadingRemoval, PelvisSpec, relative_yaw_deg_array, travel_velocity_series
from core.rotations import (
    check_rotation_matrices,
    check_unit_vector,
    inspect_rotations,
    matrix_from_axis_angle,
    orthonormalize,
    swing_twist,
)
from core.tables import (
    FORMAT_VERSION,
    TABLE_FORMAT,
    ChannelSpec,
    JointSpec,
    Side,
    Skeleton,
    Table,
    load_table,
    parse_table,
)

__all__ = [
    "FitResult",
    "FitSettings",
    "RidgeFit",
    "align_trial",
    "fit_table",
    "joint_components_about",
    "joint_motions",
    "map_joints",
    "ridge_fit",
    "select_lambda",
    "write_table",
]

Float = NDArray[np.float64]
Index = NDArray[np.intp]
Row = tuple[str, Side]
Scale = Literal["target", "column"]

#: Twist-axis candidates closer than this (cosine, about 2.6 degrees) count as one.
_SAME_AXIS_COS = 0.999
_EYE = np.eye(3)
#: A component with a standard deviation below this (degrees) carries no information (for
#: instance the twist about the up axis of the heading-free pelvis) and gets weight 0.
_FLAT_STD_DEG = 1e-6
#: A twist-axis candidate whose best coarse-grid residual exceeds the best candidate's by more
#: than this factor is not refined further (the fine steps move the axis by at most 2.5 deg).
_CONTENDER = 1.25
#: Fewest valid frames a joint side needs for the fit.
_MIN_FRAMES = 20


@dataclass(frozen=True, slots=True)
class FitSettings:
    """Settings of ``fit_table``.

    ``align_step_s``: grid step of ``core.calibration.trials.find_shift`` before its bounded refinement
    (None: its default, the finer sample interval; slower, same optimum on smooth motion).
    ``ridge_lambdas`` act on standardised components, ``ridge_scale`` says how (``ridge_fit``);
    ``search_lambda``: the penalty of the phase-2 objective (the deployed model is penalised
    too, so the search should not reward cancelling weights the final fit will not keep);
    ``lambda_rule`` ``"tolerance"`` takes the largest lambda whose inner-CV mean squared
    error is at most ``lambda_tolerance`` (relative) above the best one's, ``"min"`` the
    best one. ``inner_folds``: folds over subjects (fewer subjects: leave-one-subject-out).
    ``search_frames``: frames per joint (pooled over sides) drawn for phases 1-2;
    ``tilt_step_deg``: the finest step of the axis search. ``tilt_tolerance``: relative phase-2
    residual within which the smaller tilt of an axis wins; ``candidate_tolerance``: within
    which, between twist-axis candidates, the one with the larger phase-1 ``|r|`` wins (1 %
    of the mean squared error, about 0.5 % of the RMSE, is below any clinical relevance).
    """

    max_tilt_deg: float = 15.0
    align_window_s: float = 0.5
    align: bool = True
    align_step_s: float | None = 0.025
    ridge_lambdas: tuple[float, ...] = (0, 1e-3, 1e-2, 1e-1, 1, 10, 100)
    lambda_rule: Literal["tolerance", "min"] = "tolerance"
    lambda_tolerance: float = 0.01
    ridge_scale: Scale = "target"
    search_lambda: float = 1e-3
    inner_folds: int = 3
    search_frames: int = 20000
    tilt_step_deg: float = 0.25
    tilt_tolerance: float = 1e-3
    candidate_tolerance: float = 1e-2
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0.0 <= self.max_tilt_deg <= 45.0:
            raise ValueError(f"max_tilt_deg: expected 0 to 45 degrees, got {self.max_tilt_deg!r}")
        if not (math.isfinite(self.align_window_s) and self.align_window_s >= 0):
            raise ValueError(f"align_window_s: expected seconds >= 0, got {self.align_window_s!r}")
        step = self.align_step_s
        if step is not None and not (math.isfinite(step) and step > 0):
            raise ValueError(f"align_step_s: expected seconds > 0 or None, got {step!r}")
        lams = self.ridge_lambdas
        if not lams or not all(math.isfinite(v) and v >= 0 for v in lams):
            raise ValueError(f"ridge_lambdas: expected finite values >= 0, got {lams!r}")
        if self.lambda_rule not in ("tolerance", "min"):
            raise ValueError(f"lambda_rule: expected 'tolerance' or 'min', got {self.lambda_rule!r}")
        if self.ridge_scale not in ("target", "column"):
            raise ValueError(f"ridge_scale: expected 'target' or 'column', got {self.ridge_scale!r}")
        if not (math.isfinite(self.search_lambda) and self.search_lambda >= 0):
            raise ValueError(f"search_lambda: expected a finite value >= 0, got {self.search_lambda!r}")
        if not 0.0 <= self.lambda_tolerance < 1.0:
            raise ValueError(f"lambda_tolerance: expected 0 to 1, got {self.lambda_tolerance!r}")
        if self.inner_folds < 2:
            raise ValueError(f"inner_folds: expected at least 2, got {self.inner_folds!r}")
        if self.search_frames < 100:
            raise ValueError(f"search_frames: expected at least 100, got {self.search_frames!r}")
        if not 0.0 < self.tilt_step_deg <= 5.0:
            raise ValueError(f"tilt_step_deg: expected 0 to 5 degrees, got {self.tilt_step_deg!r}")
        for name in ("tilt_tolerance", "candidate_tolerance"):
            value = getattr(self, name)
            if not 0.0 <= value < 1.0:
                raise ValueError(f"{name}: expected 0 to 1, got {value!r}")


@dataclass(frozen=True)
class FitResult:
    """What ``fit_table`` returns.

    ``table`` is parsed from ``document`` (JSON-ready, the ``calibrations/`` schema);
    ``shifts``: trial id -> reference time shift (s); ``diagnostics``: ``channels`` (per output
    channel base name: component, signs, lambda, CV errors, in-sample r, ...), ``joints`` (per
    joint: candidates, chosen twist axis, tilts), ``skipped`` (channels not fitted, and why),
    ``pelvis_rotation`` (how the surrogate's sign and offset were set).
    """

    table: Table
    document: dict[str, Any]
    shifts: Mapping[str, float]
    diagnostics: Mapping[str, Any]


# -- joints and motions ----------------------------------------------------------------------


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


# -- ridge -----------------------------------------------------------------------------------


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


# -- the fit ---------------------------------------------------------------------------------


@dataclass
class _RowData:
    """One (joint, side) row over all trials, valid frames only, in trial and time order."""

    M: Float  # [n, 3, 3]
    trial: Index  # [n]
    subject: Index  # [n]
    ref: dict[str, Float]  # output channel name -> [n] reference (NaN where missing)


@dataclass
class _ChannelFit:
    base: str
    component: int = 0
    sign: dict[Side, int] = field(default_factory=dict)
    phase1_r: dict[Side, float] = field(default_factory=dict)
    initial_offset: float = 0.0
    sign_note: str = ""
    weights: tuple[float, float, float] = (0.0, 0.0, 0.0)
    offset: float = 0.0
    lam: float = 0.0
    cv: dict[str, Any] = field(default_factory=dict)
    in_sample_r: dict[Side, float] = field(default_factory=dict)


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


def _pearson(a: Float, b: Float) -> float:
    a = a - a.mean()
    b = b - b.mean()
    den = math.sqrt(float(a @ a) * float(b @ b))
    return float(a @ b) / den if den > 0 else 0.0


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


def _mse(m: _Moments, lam: float, scale: Scale) -> float:
    """Mean squared residual of the ridge fit (three weights and an intercept)."""
    w, a = m.solve(lam, scale)
    return max(m.sse(w, a), 0.0) / m.n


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


class _JointFit:
    """Phases 1-3 for one joint over its rows' data."""

    def __init__(self, joint: JointSpec, rows: Mapping[Side, _RowData], fitted: Sequence[ChannelSpec],
                 settings: FitSettings, rng: np.random.Generator) -> None:
        self.joint = joint
        self.rows = rows
        self.fitted = list(fitted)
        self.settings = settings
        self.sides = joint.sides
        per_side = max(1, settings.search_frames // len(self.sides))
        self.search: list[_SearchSide] = []
        for side in self.sides:
            rd = rows[side]
            Y = np.stack([rd.ref[_out_name(ch.name, side)] for ch in self.fitted], axis=-1)
            tr1 = 1.0 + np.trace(rd.M, axis1=1, axis2=2)
            # frames within ~6 degrees of a half-turn take swing_twist's quaternion path; the
            # search leaves them out (phase 3 uses every frame)
            idx = np.flatnonzero(np.isfinite(Y).all(axis=1) & (tr1 > 1e-2))
            if len(idx) > per_side:
                idx = np.sort(rng.choice(idx, per_side, replace=False))
            if len(idx) < _MIN_FRAMES:
                raise ValueError(f"joint {joint.name}{'' if side is None else '_' + side}: only {len(idx)} "
                                 "frames where the recording and every fitted reference channel "
                                 f"({[ch.name for ch in self.fitted]}) are valid")
            self.search.append(_SearchSide(rd.M[idx], Y[idx]))
        self.diag: dict[str, Any] = {}

    # phase 1 + 2 -----------------------------------------------------------------------------
    def _grams(self, e1: Float, p: Float, q: Float) -> list[Float]:
        return [ss.gram(ss.components(e1, p, q)) for ss in self.search]

    def _objective(self, e1: Float, signs: Sequence[Sequence[float]]) -> float:
        """Pooled mean squared residual (deg^2) of the unpenalised phase-3 model, summed over
        channels; independent of the swing-plane axes."""
        grams = self._grams(e1, *_perp_basis(e1))
        lam, scale = self.settings.search_lambda, self.settings.ridge_scale
        return float(sum(_mse(_channel_moments(grams, k, signs[k]), lam, scale)
                         for k in range(len(self.fitted))))

    def _phase1(self, label: str, axes: tuple[Float, Float, Float]) -> dict[str, Any]:
        grams = self._grams(*axes)
        K = len(self.fitted)
        r = np.zeros((K, len(self.sides), 3))
        for j, g in enumerate(grams):
            n = g[0, 0]
            mean = g[0] / n
            cov = g / n - np.outer(mean, mean)
            sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
            den = np.outer(sd[1:4], sd[4:])
            r[:, j, :] = np.where(den > 0, cov[1:4, 4:] / np.where(den > 0, den, 1.0), 0.0).T
        score = np.abs(r).mean(axis=1)  # [channel, component]
        choices = (list(itertools.permutations(range(3), K)) if K <= 3
                   else [tuple(int(np.argmax(score[i])) for i in range(K))])
        clinical = [i for i, ch in enumerate(self.fitted) if ch.role == "clinical"] or list(range(K))
        best = max(choices, key=lambda a: (sum(score[i, a[i]] for i in clinical),
                                           sum(score[i, a[i]] for i in range(K))))
        chans: dict[str, _ChannelFit] = {}
        signs: list[list[float]] = []
        for i, ch in enumerate(self.fitted):
            comp = best[i]
            sg = {side: (1 if r[i, j, comp] >= 0 else -1) for j, side in enumerate(self.sides)}
            cf = _ChannelFit(ch.name, component=comp, sign=sg,
                             phase1_r={side: float(r[i, j, comp]) for j, side in enumerate(self.sides)})
            if len(self.sides) == 2:  # confirm the left/right relation with the pooled model
                as_is = [float(sg[s]) for s in self.sides]
                flipped = [as_is[0], -as_is[1]]
                lam, scale = self.settings.search_lambda, self.settings.ridge_scale
                if (_mse(_channel_moments(grams, i, flipped), lam, scale)
                        < _mse(_channel_moments(grams, i, as_is), lam, scale)):
                    sg[self.sides[1]] = -sg[self.sides[1]]
                    cf.sign_note = "left sign from the pooled fit (opposite to its correlation)"
            # mean of (reference - sign * component) per side, then over the sides
            cf.initial_offset = float(np.mean([
                (g[0, 4 + i] - sg[s] * g[0, 1 + comp]) / g[0, 0]
                for g, s in zip(grams, self.sides, strict=True)]))
            chans[ch.name] = cf
            signs.append([float(sg[s]) for s in self.sides])
        return {"label": label, "axes": axes, "channels": chans, "signs": signs,
                "score": float(sum(score[i, best[i]] for i in clinical))}

    def _tilt_search(self, e1_0: Float, signs: Sequence[Sequence[float]]) -> _TiltSearch:
        return _TiltSearch(e1_0, lambda e1: self._objective(e1, signs), self.settings)

    def _turn_swing_axis(self, e1: Float, e0: Float, k: int, sign: Mapping[Side, int]) -> tuple[Float, float]:
        """``e0`` turned about ``e1`` (within the tilt bound) to the direction whose swing
        projection best fits channel ``k`` alone (largest pooled R^2 of a 1-D linear fit)."""
        max_tilt = math.radians(self.settings.max_tilt_deg)
        p = e0 - (e0 @ e1) * e1
        p /= np.linalg.norm(p)
        q = np.cross(e1, p)
        # pooled moments of (p-projection, q-projection, y) with the side sign on the inputs
        G = np.zeros((3, 3))
        n, mean = 0.0, np.zeros(3)
        parts = []
        for ss, side in zip(self.search, self.sides, strict=True):
            C = ss.components(e1, p, q)
            A = np.column_stack([sign[side] * C[:, 1], sign[side] * C[:, 2], ss.Y[:, k]])
            parts.append(A)
        A = np.concatenate(parts)
        n = float(len(A))
        mean = A.mean(axis=0)
        G = A.T @ A / n - np.outer(mean, mean)
        pp, qq, pq, py, qy = G[0, 0], G[1, 1], G[0, 1], G[0, 2], G[1, 2]
        phis = np.linspace(-max_tilt, max_tilt, 241) if max_tilt > 0 else np.zeros(1)
        c, s = np.cos(phis), np.sin(phis)
        num = (c * py + s * qy) ** 2
        den = c * c * pp + 2 * c * s * pq + s * s * qq
        r2 = np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.0)
        r2 = np.clip(r2 / max(float(G[2, 2]), 1e-300), 0.0, 1.0)  # R^2 of the 1-D fit
        # the smallest turn whose unexplained variance is within the tolerance of the best one
        ok = (1.0 - r2) <= (1.0 - r2.max()) * (1.0 + self.settings.tilt_tolerance) + 1e-12
        phi = float(phis[ok][int(np.argmin(np.abs(phis[ok])))])
        e = matrix_from_axis_angle(e1, phi) @ e0
        e /= np.linalg.norm(e)
        return e, math.degrees(abs(phi))

    def axes(self, triads: Sequence[tuple[str, Float]]) -> tuple[tuple[Float, Float, Float],
                                                                 dict[str, _ChannelFit]]:
        """Phases 1-2 over the twist-axis candidates: each row of each orthonormal triad
        (``(name, [3, 3])``), with the triad's other two rows as the swing-plane axes."""
        cands = []
        seen: list[Float] = []
        for name, triad in triads:
            for k in range(3):
                e1 = triad[k]
                if any(abs(float(e1 @ e)) > _SAME_AXIS_COS for e in seen):
                    continue  # the same twist axis as an earlier candidate
                seen.append(e1)
                others = [triad[i] for i in range(3) if i != k]
                p1 = self._phase1(f"{name}{'xyz'[k] if name == 'parent ' else 'MAV'[k]}",
                                  (e1, others[0], others[1]))
                p1["search"] = self._tilt_search(e1, p1["signs"])
                cands.append(p1)
        # coarse grid for every candidate, the fine search for those that can still win
        coarse = min(c["search"].best_cost for c in cands)
        for c in cands:
            search: _TiltSearch = c["search"]
            if search.best_cost <= coarse * _CONTENDER:
                search.refine()
            c.update(zip(("e1", "e1_tilt", "objective"), search.result(), strict=True))
        best_obj = min(c["objective"] for c in cands)
        close = [c for c in cands
                 if c["objective"] <= best_obj * (1 + self.settings.candidate_tolerance) + 1e-12]
        chosen = max(close, key=lambda c: c["score"])
        e1 = chosen["e1"]
        e2, e3 = chosen["axes"][1], chosen["axes"][2]
        tilts = {"e1": chosen["e1_tilt"], "e2": 0.0, "e3": 0.0}
        chans: dict[str, _ChannelFit] = chosen["channels"]
        for k, cf in enumerate(chans.values()):
            if cf.component == 1:
                e2, tilts["e2"] = self._turn_swing_axis(e1, e2, k, cf.sign)
            elif cf.component == 2:
                e3, tilts["e3"] = self._turn_swing_axis(e1, e3, k, cf.sign)
        self.diag = {
            "e1_candidate": chosen["label"],
            "tilt_deg": {key: round(v, 3) for key, v in tilts.items()},
            "candidates": {c["label"]: {
                "phase1_sum_abs_r": round(c["score"], 4), "phase2_mse_deg2": round(c["objective"], 4),
                "e1_tilt_deg": round(c["e1_tilt"], 3),
                "assignment": {n: cf.component for n, cf in c["channels"].items()}}
                for c in cands},
            "search_frames": {str(s): ss.n for s, ss in zip(self.sides, self.search, strict=True)},
        }
        return (e1, e2, e3), chans

    # phase 3 ---------------------------------------------------------------------------------
    def weights(self, axes: tuple[Float, Float, Float], chans: dict[str, _ChannelFit]) -> None:
        e1, e2, e3 = axes
        C = {s: _unwrap_twist(joint_components_about(self.rows[s].M, e1, e2, e3), self.rows[s].trial)
             for s in self.sides}
        for ch in self.fitted:
            cf = chans[ch.name]
            Xs, ys, gs, ok_s = [], [], [], {}
            for s in self.sides:
                rd = self.rows[s]
                y = rd.ref[_out_name(ch.name, s)]
                ok = np.isfinite(y)
                ok_s[s] = ok
                Xs.append(cf.sign[s] * C[s][ok])
                ys.append(y[ok])
                gs.append(rd.subject[ok])
            X, y, g = np.concatenate(Xs), np.concatenate(ys), np.concatenate(gs)
            lam, report = select_lambda(X, y, g, self.settings.ridge_lambdas,
                                        folds=self.settings.inner_folds, seed=self.settings.seed,
                                        rule=self.settings.lambda_rule,
                                        tolerance=self.settings.lambda_tolerance,
                                        scale=self.settings.ridge_scale)
            fit = ridge_fit(X, y, lam, scale=self.settings.ridge_scale)
            w = fit.weights
            if w[cf.component] < 0:  # convention: the assigned component's weight is positive
                w = -w
                cf.sign = {s: -v for s, v in cf.sign.items()}
            cf.weights = (float(w[0]), float(w[1]), float(w[2]))
            cf.offset = fit.intercept
            cf.lam = lam
            cf.cv = report
            for s in self.sides:
                pred = cf.sign[s] * (C[s][ok_s[s]] @ w) + fit.intercept
                cf.in_sample_r[s] = _pearson(pred, self.rows[s].ref[_out_name(ch.name, s)][ok_s[s]])


def _assemble(trials: Sequence[Trial], skeleton: Skeleton, joints: Sequence[JointSpec],
              names: Sequence[str], settings: FitSettings, subject_index: Mapping[str, int],
              ) -> tuple[dict[Row, _RowData], dict[str, float]]:
    """Motions and shifted references of every trial, valid frames only."""
    align_rows = {}
    for joint in joints:
        for side in joint.sides:
            for ch in joint.channels:
                name = _out_name(ch.name, side)
                if name in ALIGN_COORDINATES:
                    align_rows[name] = (joint.name, side)
    parts: dict[Row, list[tuple[Float, int, int, dict[str, Float]]]] = {}
    shifts: dict[str, float] = {}
    for ti, trial in enumerate(trials):
        rec = trial.recording
        try:
            motions = joint_motions(rec, skeleton, joints)
        except ValueError as exc:
            raise ValueError(f"trial {_trial_label(trial)}: {exc}") from None
        shift = 0.0
        if settings.align:
            preds, targets = [], []
            for name, row in align_rows.items():
                if name in trial.reference:
                    preds.append(_principal_components(motions[row]))
                    targets.append(np.asarray(trial.reference[name], dtype=np.float64))
            if preds:
                shift = float(find_shift(rec.t, preds, trial.ref_time, targets,
                                         window_s=settings.align_window_s, step_s=settings.align_step_s))
        shifts[_trial_label(trial)] = shift
        ref = reference_at(trial, rec.t, shift_s=shift)
        subj = subject_index[str(trial.spec.subject)]
        for row, M in motions.items():
            ok = np.isfinite(M).all(axis=(1, 2))
            side = row[1]
            chan = {}
            for base in names:
                name = _out_name(base, side)
                if name in ref:
                    chan[name] = np.asarray(ref[name], dtype=np.float64)[ok]
            parts.setdefault(row, []).append((M[ok], ti, subj, chan))
    rows: dict[Row, _RowData] = {}
    for row, items in parts.items():
        keys = set(items[0][3]).intersection(*(set(it[3]) for it in items))
        rows[row] = _RowData(
            M=np.concatenate([it[0] for it in items]),
            trial=np.concatenate([np.full(len(it[0]), it[1], dtype=np.intp) for it in items]),
            subject=np.concatenate([np.full(len(it[0]), it[2], dtype=np.intp) for it in items]),
            ref={k: np.concatenate([it[3][k] for it in items]) for k in keys},
        )
    return rows, shifts


def _anatomical_triad(trials: Sequence[Trial], skeleton: Skeleton, joint: JointSpec) -> Float | None:
    """The world's anatomical axes at rest, rows ``(M, A, V)`` (lateral, forward, up), in the
    joint's parent frame at rest (the root: the pelvis's), averaged over the trials' rest poses;
    None without a usable rest pose or forward direction. ``V`` is the skeleton's up axis,
    ``A`` the horizontal part of the rest pelvis's forward axis (``pelvis_forward``). For a
    bilateral joint the first side's parent is used (the table shares its axes over sides)."""
    side = joint.sides[0]
    frame = joint.parent[side] or joint.child[side]
    total = np.zeros((3, 3))
    for trial in trials:
        rec = trial.recording
        if rec.rest is None:
            if skeleton.rest_pose != "identity":
                return None
            rest_of = {name: _EYE for name in rec.segments}
        else:
            rest_of = dict(zip(rec.segments, rec.rest, strict=True))
        pelvis = skeleton.roles["pelvis"]
        if pelvis not in rest_of or frame not in rest_of:
            return None
        up = check_unit_vector(skeleton.up if rec.up is None else rec.up, name="up", tol=1e-3)
        fwd = rest_of[pelvis] @ np.asarray(skeleton.pelvis_forward, dtype=np.float64)
        fwd = fwd - (fwd @ up) * up
        norm = float(np.linalg.norm(fwd))
        if norm < 0.1:  # the rest pelvis faces up or down: no forward direction
            return None
        A = fwd / norm
        world = np.stack([np.cross(A, up), A, up])  # rows M, A, V
        total += world @ rest_of[frame]  # rows: the axes in the frame's coordinates
    out: Float = orthonormalize(total)
    return out


def _travel_yaw(trials: Sequence[Trial], skeleton: Skeleton, joint: JointSpec,
                shifts: Mapping[str, float], template_ch: ChannelSpec) -> tuple[int, float, str]:
    """Sign and offset of the pelvis_rotation surrogate: least squares when possible."""
    name = template_ch.name
    why = ""
    if not all(name in t.reference for t in trials):
        why = f"no {name!r} reference in every trial"
    elif not all(t.recording.root is not None for t in trials):
        why = "a recording without root positions"
    if why:
        return (template_ch.sign[None], template_ch.offset_deg,
                f"template {name} sign and offset copied ({why})")
    spec = PelvisSpec()
    forward_local = np.asarray(skeleton.pelvis_forward, dtype=np.float64)
    yaws, refs = [], []
    for trial in trials:
        rec = trial.recording
        assert rec.root is not None
        up_arr = check_unit_vector(skeleton.up if rec.up is None else rec.up, name="up", tol=1e-3)
        up = (float(up_arr[0]), float(up_arr[1]), float(up_arr[2]))
        pelvis = rec.segments.index(joint.child[None])
        forward = rec.R[:, pelvis] @ forward_local
        vel = travel_velocity_series(rec.t, rec.root, spec, up)
        yaws.append(relative_yaw_deg_array(forward, vel, up, spec.min_speed_m_s))
        refs.append(np.asarray(reference_at(trial, rec.t, shift_s=shifts[_trial_label(trial)])[name]))
    yaw, ref = np.concatenate(yaws), np.concatenate(refs)
    ok = np.isfinite(yaw) & np.isfinite(ref)
    if ok.sum() < 2:
        return (template_ch.sign[None], template_ch.offset_deg,
                f"template {name} sign and offset copied (fewer than 2 frames with a defined yaw)")
    fits = []
    for sign in (1, -1):
        resid = ref[ok] - sign * yaw[ok]
        offset = float(resid.mean())
        fits.append((float(np.mean((resid - offset) ** 2)), sign, offset))
    mse, sign, offset = min(fits)
    return sign, offset, (f"sign and offset fitted by least squares on {int(ok.sum())} frames "
                          f"(rms residual {math.sqrt(mse):.2f} deg)")


class _Timer:
    """Seconds per phase, summed, from a caller's clock (core reads none itself)."""

    def __init__(self, clock: Callable[[], float] | None) -> None:
        self.clock = clock
        self.seconds: dict[str, float] = {}
        self.last = clock() if clock is not None else 0.0

    def __call__(self, phase: str) -> None:
        if self.clock is not None:
            now = self.clock()
            self.seconds[phase] = self.seconds.get(phase, 0.0) + now - self.last
            self.last = now


def _classify(joint: JointSpec, trials: Sequence[Trial]
              ) -> tuple[list[ChannelSpec], list[ChannelSpec], list[dict[str, Any]]]:
    """The joint's component channels to fit (a reference in every trial), its raw-component
    informational channels (``knee_c1``) without a reference, and the skipped ones."""
    fitted, raw, skipped = [], [], []
    for ch in joint.channels:
        if ch.source != "components":
            continue
        lacking = [(_trial_label(t), _out_name(ch.name, s)) for t in trials for s in joint.sides
                   if _out_name(ch.name, s) not in t.reference]
        if not lacking:
            fitted.append(ch)
        elif ch.role == "informational" and re.fullmatch(rf"{joint.name}_c[012]", ch.name):
            raw.append(ch)
        else:
            missing = sorted({n for _, n in lacking})
            where = sorted({t for t, _ in lacking})
            skipped.append({"channel": ch.name, "joint": joint.name, "reference": missing,
                            "trials": where[:10], "n_trials": len(where),
                            "reason": f"no reference coordinate {missing} in {len(where)} of "
                                      f"{len(trials)} trials (first: {where[0]})"})
    return fitted, raw, skipped


def fit_table(
    trials: Sequence[Trial],
    skeleton: Skeleton,
    *,
    template: Table | str = "soma_gemx",
    settings: FitSettings = FitSettings(),
    table_id: str,
    version: str = "1.0.0",
    title: str = "",
    estimator: str = "",
    provenance: Mapping[str, Any] | None = None,
    heldout: Mapping[str, Mapping[str, float]] | None = None,
    clock: Callable[[], float] | None = None,
) -> FitResult:
    """Fit a calibration table for ``skeleton`` to the trials' reference angles (three phases).

    ``provenance`` is merged into the document's (``dataset``, ``date``, ...; the date is
    the caller's: core reads no clock). The status is ``validated`` only when it holds
    ``validation`` and ``metrics`` (held-out results), else ``uncalibrated``. ``heldout``:
    optional per output channel (``knee_angle_r``) held-out metrics (``mae_deg``, ``cmae_deg``,
    ``r``, ``rmse_deg``, ``r_unreliable``), written to the channels; a clinical channel's
    regime then follows its mean held-out r (>= 0.8 strong, >= 0.6 moderate, else limited).
    ``clock`` (e.g. ``time.perf_counter``): phase timings in ``diagnostics["timings_s"]``.
    Raises ``ValueError`` for no trials, a trial lacking a segment (naming both), or nothing
    to fit.
    """
    if not trials:
        raise ValueError("fit_table: no trials")
    timer = _Timer(clock)
    tmpl = load_table(template) if isinstance(template, str) else template
    joints = map_joints(tmpl, skeleton)
    subjects = sorted({str(t.spec.subject) for t in trials})
    subject_index = {s: i for i, s in enumerate(subjects)}
    names = sorted({ch.name for j in joints for ch in j.channels if ch.source == "components"})
    rows, shifts = _assemble(trials, skeleton, joints, names, settings, subject_index)
    timer("motions and alignment")
    rng = np.random.default_rng(settings.seed)
    skipped: list[dict[str, Any]] = []
    chan_diag: dict[str, Any] = {}
    joint_diag: dict[str, Any] = {}
    joint_docs: list[dict[str, Any]] = []
    yaw_note = ""
    for joint in joints:
        fitted, raw, skipped_here = _classify(joint, trials)
        skipped += skipped_here
        if not fitted:
            joint_diag[joint.name] = {"skipped": "no component channel of this joint has a reference"}
            continue
        jf = _JointFit(joint, {s: rows[(joint.name, s)] for s in joint.sides}, fitted, settings, rng)
        triads: list[tuple[str, Float]] = [("parent ", _EYE)]
        anatomical = _anatomical_triad(trials, skeleton, joint)
        if anatomical is not None:
            triads.insert(0, ("rest ", anatomical))
        axes, chans = jf.axes(triads)
        timer("phases 1-2: axes")
        jf.weights(axes, chans)
        timer("phase 3: weights")
        joint_diag[joint.name] = jf.diag
        free = [c for c in range(3) if c not in {cf.component for cf in chans.values()}]
        out_channels: list[dict[str, Any]] = []
        for ch in joint.channels:
            if ch.source == "travel_yaw":
                sign, offset, yaw_note = _travel_yaw(trials, skeleton, joint, shifts, ch)
                out_channels.append(_channel_doc(ch, joint, sign={None: sign}, weights=None,
                                                 offset=offset, component=ch.component, r=None,
                                                 heldout=heldout, notes=yaw_note))
            elif ch.name in chans:
                cf = chans[ch.name]
                note = f"; {cf.sign_note}" if cf.sign_note else ""
                out_channels.append(_channel_doc(
                    ch, joint, sign=cf.sign, weights=cf.weights, offset=cf.offset,
                    component=cf.component, r=cf.in_sample_r, heldout=heldout,
                    notes=f"fitted: ridge lambda {cf.lam:g} on standardised components "
                          f"({_rule_text(settings)}){note}"))
                chan_diag[ch.name] = _channel_diag(joint, cf, jf.diag)
            elif ch in raw and free:
                out_channels.append(_raw_channel_doc(ch, joint, free.pop(0)))
        joint_docs.append(_joint_doc(joint, axes, out_channels))
    if not joint_docs:
        raise ValueError(f"fit_table: no channel of template {tmpl.id!r} has a reference coordinate "
                         f"in every trial (skipped: {[s['channel'] for s in skipped]})")
    document = _document(tmpl, skeleton, joint_docs, trials, subjects, shifts, settings, skipped,
                         table_id=table_id, version=version, title=title, estimator=estimator,
                         provenance=provenance)
    table = parse_table(document, doc=table_id, skeleton=skeleton)
    timer("document")
    diagnostics: dict[str, Any] = {"channels": chan_diag, "joints": joint_diag, "skipped": skipped,
                                   "pelvis_rotation": yaw_note or "no travel_yaw channel in the template"}
    if clock is not None:
        diagnostics["timings_s"] = dict(timer.seconds)
    return FitResult(table=table, document=document, shifts=shifts, diagnostics=diagnostics)


def _channel_diag(joint: JointSpec, cf: _ChannelFit, joint_diag: Mapping[str, Any]) -> dict[str, Any]:
    return {
        "joint": joint.name, "component": cf.component,
        "sign": {str(s): v for s, v in cf.sign.items()}, "sign_note": cf.sign_note,
        "phase1_r": {str(s): round(v, 4) for s, v in cf.phase1_r.items()},
        "initial_offset_deg": round(cf.initial_offset, 4),
        "weights": list(cf.weights), "offset_deg": cf.offset, "lambda": cf.lam, "cv": cf.cv,
        "in_sample_r": {str(s): round(v, 4) for s, v in cf.in_sample_r.items()},
        "e1_candidate": joint_diag["e1_candidate"], "tilt_deg": joint_diag["tilt_deg"],
    }


# -- the document ----------------------------------------------------------------------------


def _rule_text(settings: FitSettings) -> str:
    if settings.lambda_rule == "min":
        return "inner-CV minimum"
    return f"largest within {100 * settings.lambda_tolerance:g} % of the inner-CV minimum"


def _r(x: float, nd: int = 6) -> float:
    return float(round(x, nd)) + 0.0  # + 0.0 turns -0.0 into 0.0


def _per_side(values: Mapping[Side, Any], sides: tuple[Side, ...]) -> Any:
    return values[None] if sides == (None,) else {str(s): values[s] for s in sides}


def _regime(ch: ChannelSpec, joint: JointSpec, heldout: Mapping[str, Mapping[str, float]] | None) -> Any:
    if heldout is None:
        return ch.regime
    rs = [heldout[n]["r"] for s in joint.sides if (n := _out_name(ch.name, s)) in heldout
          and "r" in heldout[n]]
    if not rs:
        return ch.regime
    r = float(np.mean(rs))
    return "strong" if r >= 0.8 else "moderate" if r >= 0.6 else "limited"


def _channel_doc(ch: ChannelSpec, joint: JointSpec, *, sign: Mapping[Side, int],
                 weights: tuple[float, float, float] | None, offset: float, component: int | None,
                 r: Mapping[Side, float] | None, heldout: Mapping[str, Mapping[str, float]] | None,
                 notes: str) -> dict[str, Any]:
    sides = joint.sides
    doc: dict[str, Any] = {"name": ch.name, "label": ch.label, "role": ch.role}
    if ch.source == "travel_yaw":
        doc["source"] = "travel_yaw"
    if component is not None:
        doc["component"] = component
    if weights is not None:
        doc["weights"] = [_r(w) for w in weights]
    doc["offset_deg"] = _r(offset)
    doc["sign"] = _per_side({s: int(sign[s]) for s in sides}, sides)
    doc["positive"] = ch.positive
    if ch.role == "clinical":
        doc["regime"] = _regime(ch, joint, heldout) or "limited"
    if r is not None:
        doc["in_sample_r"] = _per_side({s: _r(r[s], 4) for s in sides}, sides)
    if heldout is not None:
        held = {s: heldout[_out_name(ch.name, s)] for s in sides if _out_name(ch.name, s) in heldout}
        if len(held) == len(sides):
            keys = ("mae_deg", "cmae_deg", "r", "rmse_deg")
            cleaned = {s: {**{k: _r(float(v[k]), 4) for k in keys if k in v},
                           **({"r_unreliable": bool(v["r_unreliable"])} if "r_unreliable" in v else {})}
                       for s, v in held.items()}
            doc["heldout"] = _per_side(cleaned, sides)
    if notes:
        doc["notes"] = notes
    return doc


_COMPONENT_WORDS = ("twist", "swing·e2", "swing·e3")


def _raw_channel_doc(ch: ChannelSpec, joint: JointSpec, comp: int) -> dict[str, Any]:
    """An informational raw-component channel on component ``comp`` (renamed if it moved)."""
    if ch.component == comp:
        name, label, positive = ch.name, ch.label, ch.positive
    else:
        title = joint.name.capitalize()
        name = f"{joint.name}_c{comp}"
        label = f"{title} off-axis c{comp} ({_COMPONENT_WORDS[comp]})"
        positive = f"raw {_COMPONENT_WORDS[comp]} component, no clinical meaning"
    weights = [0.0, 0.0, 0.0]
    weights[comp] = 1.0
    return {"name": name, "label": label, "role": "informational", "component": comp,
            "weights": weights, "offset_deg": 0.0,
            "sign": _per_side(dict.fromkeys(joint.sides, 1), joint.sides),
            "positive": positive, "notes": "raw component the fitted channels of this joint do not use"}


def _joint_doc(joint: JointSpec, axes: tuple[Float, Float, Float],
               channels: list[dict[str, Any]]) -> dict[str, Any]:
    def seg(names: Mapping[Side, str | None]) -> Any:
        values = [names[s] for s in joint.sides]
        return values[0] if len(set(values)) == 1 else {str(s): names[s] for s in joint.sides}

    doc: dict[str, Any] = {"name": joint.name}
    if joint.sides != (None,):
        doc["sides"] = ["r", "l"]
    doc["parent"] = seg(joint.parent)
    doc["child"] = seg(joint.child)
    for key, e in zip(("e1", "e2", "e3"), axes, strict=True):
        doc[key] = [_r(float(v)) for v in e / np.linalg.norm(e)]
    doc["channels"] = channels
    return doc


def _document(tmpl: Table, skeleton: Skeleton, joints: list[dict[str, Any]], trials: Sequence[Trial],
              subjects: Sequence[str], shifts: Mapping[str, float], settings: FitSettings,
              skipped: list[dict[str, Any]], *, table_id: str, version: str, title: str,
              estimator: str, provenance: Mapping[str, Any] | None) -> dict[str, Any]:
    given = dict(provenance or {})
    validated = "validation" in given and "metrics" in given
    values = np.array(list(shifts.values()))
    prov: dict[str, Any] = {
        "source": (f"fitted by jointangles core.calibration.fitting (three-phase calibration, "
                   f"Kardolus et al. "
                   f"section 2.3) with template {tmpl.id!r} {tmpl.version}"),
        "dataset": "unspecified",
        "date": "unspecified",  # the caller's (core reads no clock): provenance={"date": ...}
        "trials": [_trial_label(t) for t in trials],
        "subjects": list(subjects),
        "n_frames": int(sum(t.recording.n_frames for t in trials)),
        "settings": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(settings).items()},
        "software": "jointangles core.calibration.fitting",
        "shifts_s": {"n": len(values), "mean": _r(float(values.mean()), 5),
                     "min": _r(float(values.min()), 5), "max": _r(float(values.max()), 5),
                     "max_abs": _r(float(np.abs(values).max()), 5)},
        "assumptions": [
            "twist-axis candidates: the world's anatomical axes at rest (from the skeleton's up "
            "axis, the rest pelvis's forward axis and the rest pose) and the parent frame's "
            f"principal axes, in the parent frame; tilts within {settings.max_tilt_deg:g} degrees",
            f"ridge penalty on the weights (components scaled by {settings.ridge_scale!r}), "
            "intercept free; one weight set and offset per bilateral pair, the side sign "
            "multiplied into the input",
            "bilateral joints share the first side's axes (the table format)",
        ],
    }
    if skipped:
        prov["skipped_channels"] = [{"channel": s["channel"], "reason": s["reason"]} for s in skipped]
    prov.update(given)
    return {
        "format": TABLE_FORMAT,
        "format_version": FORMAT_VERSION,
        "id": table_id,
        "version": version,
        "title": title or f"{skeleton.body_model} table fitted to {prov['dataset']}",
        "body_model": skeleton.body_model,
        "estimator": estimator or (tmpl.estimator if tmpl.body_model == skeleton.body_model
                                   else "unspecified"),
        "status": "validated" if validated else "uncalibrated",
        "provenance": prov,
        "joints": joints,
    }


def write_table(path: str | Path, document: Mapping[str, Any]) -> None:
    """Write a table document as pretty JSON (short lists and objects on one line) + newline."""
    Path(path).write_text(_pretty(document, 0) + "\n", encoding="utf-8")


def _pretty(value: Any, level: int) -> str:
    flat = json.dumps(value, ensure_ascii=False)
    if len(flat) + 2 * level <= 100 or not isinstance(value, dict | list) or not value:
        return flat
    pad, inner = "  " * level, "  " * (level + 1)
    if isinstance(value, dict):
        items = [f"{inner}{json.dumps(k, ensure_ascii=False)}: {_pretty(v, level + 1)}"
                 for k, v in value.items()]
        return "{\n" + ",\n".join(items) + f"\n{pad}}}"
    return "[\n" + ",\n".join(f"{inner}{_pretty(v, level + 1)}" for v in value) + f"\n{pad}]"


# -- held-out alignment ----------------------------------------------------------------------


def align_trial(trial: Trial, table: Table, *, window_s: float = 0.5, step_s: float | None = 0.025) -> float:
    """Shift (s) of ``trial``'s reference against ``table``'s predictions (``extract_batch``,
    no filter), pooled over the ``ALIGN_COORDINATES`` both have; 0 when none. ``step_s``: the
    grid step of ``core.calibration.trials.find_shift`` (as ``FitSettings.align_step_s``; None: its own)."""
    rec = trial.recording
    series = extract_batch(table, rec.R, rec.t, segments=rec.segments, root=rec.root, rest=rec.rest,
                           up=rec.up, filter=FilterSpec(kind="none"))
    names = [c.name for c in series.channels]
    preds, targets = [], []
    for name in ALIGN_COORDINATES:
        if name in names and name in trial.reference:
            preds.append(series.angles[:, names.index(name)])
            targets.append(np.asarray(trial.reference[name], dtype=np.float64))
    if not preds:
        return 0.0
    return float(find_shift(rec.t, preds, trial.ref_time, targets, window_s=window_s, step_s=step_s))
