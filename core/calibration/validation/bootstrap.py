"""Subject-bootstrap intervals: draw multiplicities times per-subject sums (``Bootstrap``,
``Interval``), shared by the pooled metrics and the paired comparison."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from core.calibration.validation.scoring import TrialScore

Float = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class Interval:
    """A point estimate and its 95 % percentile bootstrap interval."""

    value: float
    low: float
    high: float


@dataclass(frozen=True, slots=True)
class Bootstrap:
    """Subject-bootstrap intervals: ``draws`` resamples of the subjects with replacement."""

    draws: int
    seed: int
    subjects: tuple[str, ...]
    mae_matched: Interval
    cmae_matched: Interval
    mae_clinical: Interval
    channels: Mapping[str, Interval]  # per-channel MAE


def _natural_key(text: str) -> tuple[int, int | str]:
    return (0, int(text)) if text.isdigit() else (1, text)


def _subject_sums(scores: Sequence[TrialScore], subjects: Sequence[str],
                  names: Sequence[str]) -> tuple[Float, Float, Float]:
    """Per subject and channel: ``sum|e|``, ``sum|e - bias|`` and frame counts ``[S, K]``."""
    si = {s: i for i, s in enumerate(subjects)}
    ki = {n: k for k, n in enumerate(names)}
    A, C, N = (np.zeros((len(subjects), len(names))) for _ in range(3))
    for ts in scores:
        i = si[ts.subject]
        for name, cs in ts.channels.items():
            if name in ki:
                A[i, ki[name]] += cs.sum_abs
                C[i, ki[name]] += cs.sum_abs_centred
                N[i, ki[name]] += cs.n
    return A, C, N


def _multiplicities(n_subjects: int, draws: int, seed: int) -> Float:
    """``[draws, S]`` how often each subject appears in each resample (rows sum to ``S``)."""
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, n_subjects, size=(draws, n_subjects))
    flat = (idx + n_subjects * np.arange(draws)[:, None]).ravel()
    out: Float = np.bincount(flat, minlength=draws * n_subjects).reshape(draws, n_subjects).astype(
        np.float64)
    return out


def _ratio(num: Float, den: Float) -> Float:
    out: Float = np.divide(num, den, out=np.full(num.shape, np.nan), where=den > 0)
    return out


def _mean_over(values: Float, columns: Sequence[int]) -> Float:
    """Row means of ``values[:, columns]`` ignoring NaN (NaN where none is defined), no warning."""
    if not columns:
        return np.full(values.shape[0], np.nan)
    sub = values[:, list(columns)]
    ok = np.isfinite(sub)
    count = ok.sum(axis=1)
    return _ratio(np.where(ok, sub, 0.0).sum(axis=1), count.astype(np.float64))


def _interval(value: float, draws: Float) -> Interval:
    finite = draws[np.isfinite(draws)]
    if not len(finite):
        return Interval(value, math.nan, math.nan)
    low, high = np.percentile(finite, [2.5, 97.5])
    return Interval(value, float(low), float(high))


def _bootstrap(scores: Sequence[TrialScore], names: Sequence[str], matched: Sequence[str],
               clinical: Sequence[str], draws: int, seed: int) -> Bootstrap | None:
    subjects = tuple(sorted({s.subject for s in scores}, key=_natural_key))
    if draws <= 0 or not names:
        return None
    A, C, N = _subject_sums(scores, subjects, names)
    M = _multiplicities(len(subjects), draws, seed)
    mn = M @ N
    mae, cmae = _ratio(M @ A, mn), _ratio(M @ C, mn)
    point_mae, point_cmae = _ratio(A.sum(0), N.sum(0)), _ratio(C.sum(0), N.sum(0))
    col = {n: k for k, n in enumerate(names)}
    mcols = [col[n] for n in matched if n in col]
    ccols = [col[n] for n in clinical if n in col]

    def both(values: Float, point: Float, cols: list[int]) -> Interval:
        return _interval(float(_mean_over(point[None], cols)[0]), _mean_over(values, cols))

    return Bootstrap(
        draws=draws, seed=seed, subjects=subjects,
        mae_matched=both(mae, point_mae, mcols), cmae_matched=both(cmae, point_cmae, mcols),
        mae_clinical=both(mae, point_mae, ccols),
        channels={n: _interval(float(point_mae[k]), mae[:, k]) for n, k in col.items()},
    )
