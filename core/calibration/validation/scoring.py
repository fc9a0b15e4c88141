"""Scoring one trial with one table: its errors per channel and the sums the pooled metrics need."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from core.calibration.trials import Trial, reference_at
from core.extractor import extract_batch
from core.filters import FilterSpec
from core.tables import Table

Float = NDArray[np.float64]


@dataclass(frozen=True, slots=True, eq=False)
class ChannelScore:
    """One trial, one channel: ``pred``/``ref [n]`` degrees over the frames where both are
    finite, and the sums the pooled metrics need (``e = pred - ref``)."""

    n: int
    sum_abs: float  # sum |e|
    sum_sq: float  # sum e^2
    bias: float  # mean e
    sum_abs_centred: float  # sum |e - bias|
    mean_pred: float
    mean_ref: float
    ss_pred: float  # sum (pred - mean_pred)^2
    ss_ref: float
    sp: float  # sum (pred - mean_pred)(ref - mean_ref)
    range_ref: float  # max - min of ref
    pred: Float
    ref: Float

    @classmethod
    def from_arrays(cls, pred: Float, ref: Float) -> ChannelScore:
        """Score paired samples (already restricted to frames where both are finite)."""
        e = pred - ref
        bias = float(e.mean())
        dp, dr = pred - pred.mean(), ref - ref.mean()
        return cls(n=len(e), sum_abs=float(np.abs(e).sum()), sum_sq=float(e @ e), bias=bias,
                   sum_abs_centred=float(np.abs(e - bias).sum()), mean_pred=float(pred.mean()),
                   mean_ref=float(ref.mean()), ss_pred=float(dp @ dp), ss_ref=float(dr @ dr),
                   sp=float(dp @ dr), range_ref=float(ref.max() - ref.min()), pred=pred, ref=ref)

    @property
    def errors(self) -> Float:
        """``pred - ref [n]`` degrees."""
        out: Float = self.pred - self.ref
        return out

    @property
    def centred(self) -> Float:
        """Errors with this trial's bias removed ``[n]`` degrees."""
        out: Float = self.errors - self.bias
        return out

    @property
    def mae(self) -> float:
        return self.sum_abs / self.n

    @property
    def r(self) -> float:
        """This trial's Pearson r (NaN when either series is constant)."""
        den = math.sqrt(self.ss_pred * self.ss_ref)
        return self.sp / den if den > 0 else math.nan


@dataclass(frozen=True, slots=True)
class TrialScore:
    """One trial scored with one table; ``channels`` maps channel name to its score."""

    trial_id: str
    subject: str
    activity: str | None
    camera: str | None
    table_id: str
    shift_s: float
    n_frames: int
    n_valid: int  # frames the extractor accepted
    channels: Mapping[str, ChannelScore]


def score_trial(trial: Trial, table: Table, *, filter: FilterSpec | None = None,
                shift_s: float = 0.0) -> TrialScore:
    """Score ``trial`` with ``table``: extraction over its recording, reference at
    ``t + shift_s``; every channel both have with at least one frame where both are finite.

    Raises ``ValueError`` naming the trial when the table cannot read its recording or no
    channel can be scored.
    """
    rec = trial.recording
    try:
        series = extract_batch(table, rec.R, rec.t, segments=rec.segments, root=rec.root,
                               rest=rec.rest, up=rec.up, filter=filter)
    except ValueError as exc:
        raise ValueError(f"trial {trial.spec.id}: {trial.spec.recording.name}: {exc}") from None
    ref = reference_at(trial, rec.t, shift_s=shift_s)
    scores: dict[str, ChannelScore] = {}
    for k, ch in enumerate(series.channels):
        if ch.name not in ref:
            continue
        p, r = series.angles[:, k], np.asarray(ref[ch.name], dtype=np.float64)
        both = np.isfinite(p) & np.isfinite(r)
        if both.any():
            scores[ch.name] = ChannelScore.from_arrays(p[both], r[both])
    spec = trial.spec
    if not scores:
        raise ValueError(f"trial {spec.id}: no channel of table {table.id!r} overlaps its "
                         f"reference in time and name (reference has {sorted(ref)})")
    return TrialScore(trial_id=spec.id, subject=str(spec.subject), activity=spec.activity,
                      camera=None if spec.camera is None else str(spec.camera), table_id=table.id,
                      shift_s=float(shift_s), n_frames=len(rec.t), n_valid=int(series.valid.sum()),
                      channels=scores)
