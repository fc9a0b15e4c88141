"""Phases 1-3 for one joint (``_JointFit``): twist-axis candidates and component assignment,
axis refinement, then the ridge weights and offsets of its channels."""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from core.calibration.fitting.axis_search import _channel_moments, _perp_basis, _SearchSide, _TiltSearch
from core.calibration.fitting.motions import Index, _out_name, _unwrap_twist, joint_components_about
from core.calibration.fitting.ridge import _mse, ridge_fit, select_lambda
from core.calibration.fitting.settings import FitSettings
from core.rotations import (
    matrix_from_axis_angle,
)
from core.tables import (
    ChannelSpec,
    JointSpec,
    Side,
)

Float = NDArray[np.float64]

#: Twist-axis candidates closer than this (cosine, about 2.6 degrees) count as one.
_SAME_AXIS_COS = 0.999

#: A twist-axis candidate whose best coarse-grid residual exceeds the best candidate's by more
#: than this factor is not refined further (the fine steps move the axis by at most 2.5 deg).
_CONTENDER = 1.25
#: Fewest valid frames a joint side needs for the fit.
_MIN_FRAMES = 20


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


def _pearson(a: Float, b: Float) -> float:
    a = a - a.mean()
    b = b - b.mean()
    den = math.sqrt(float(a @ a) * float(b @ b))
    return float(a @ b) / den if den > 0 else 0.0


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
