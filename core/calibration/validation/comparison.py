"""Two evaluations of the same trials compared by a paired subject bootstrap (``compare``)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from core.calibration.validation.bootstrap import (
    Interval,
    _interval,
    _mean_over,
    _multiplicities,
    _ratio,
    _subject_sums,
)
from core.calibration.validation.evaluation import Evaluation
from core.calibration.validation.metrics import MATCHED_15


@dataclass(frozen=True, slots=True)
class ChannelComparison:
    """One channel's pooled MAE under ``a`` and ``b`` and the paired difference ``b - a``."""

    name: str
    mae_a: float
    mae_b: float
    diff: Interval


@dataclass(frozen=True, slots=True)
class Comparison:
    """``b`` against ``a`` on the same trials, paired by subject (degrees; ``b - a`` < 0 means
    ``b`` is more accurate)."""

    label_a: str
    label_b: str
    subjects: tuple[str, ...]
    n_trials: int
    matched_channels: tuple[str, ...]  # matched channels both scored
    mae_a: float
    mae_b: float
    diff: Interval  # matched mean MAE, b - a
    share_b_worse: float  # fraction of draws with b - a > 0
    channels: tuple[ChannelComparison, ...]
    draws: int
    seed: int


def compare(a: Evaluation, b: Evaluation, *, bootstrap: int = 20000, seed: int = 0) -> Comparison:
    """Paired subject bootstrap of ``b - a``: one multiplicity matrix drives both evaluations.

    The matched mean is taken over the ``MATCHED_15`` channels that both score. Raises
    ``ValueError`` unless both scored exactly the same trials with the same subjects.
    """
    sa = {s.trial_id: s.subject for s in a.scores}
    sb = {s.trial_id: s.subject for s in b.scores}
    if sa != sb:
        only_a, only_b = sorted(set(sa) - set(sb)), sorted(set(sb) - set(sa))
        moved = sorted(i for i in set(sa) & set(sb) if sa[i] != sb[i])
        raise ValueError(f"compare: {a.label!r} and {b.label!r} must score the same trials: only in "
                         f"the first {only_a[:10]}, only in the second {only_b[:10]}, subject "
                         f"differs for {moved[:10]}")
    if bootstrap <= 0:
        raise ValueError(f"compare: bootstrap must be a positive number of draws, got {bootstrap}")
    names = [n for n in a.metrics if n in b.metrics]
    subjects = a.subjects
    Aa, _, Na = _subject_sums(a.scores, subjects, names)
    Ab, _, Nb = _subject_sums(b.scores, subjects, names)
    M = _multiplicities(len(subjects), bootstrap, seed)
    da, db = _ratio(M @ Aa, M @ Na), _ratio(M @ Ab, M @ Nb)
    pa, pb = _ratio(Aa.sum(0), Na.sum(0)), _ratio(Ab.sum(0), Nb.sum(0))
    cols = [names.index(n) for n in MATCHED_15 if n in names]
    diff_draws = _mean_over(db, cols) - _mean_over(da, cols)
    ma, mb = float(_mean_over(pa[None], cols)[0]), float(_mean_over(pb[None], cols)[0])
    finite = diff_draws[np.isfinite(diff_draws)]
    per = tuple(ChannelComparison(n, float(pa[k]), float(pb[k]),
                                  _interval(float(pb[k] - pa[k]), db[:, k] - da[:, k]))
                for k, n in enumerate(names))
    return Comparison(
        label_a=a.label, label_b=b.label, subjects=subjects, n_trials=len(sa),
        matched_channels=tuple(names[k] for k in cols), mae_a=ma, mae_b=mb,
        diff=_interval(mb - ma, diff_draws),
        share_b_worse=float((finite > 0).mean()) if len(finite) else math.nan,
        channels=per, draws=bootstrap, seed=seed,
    )
