"""Pooled accuracy per channel over scored trials (``ChannelMetrics``) and summary rows
(``Summary``).

Pooled metrics per channel (Table B1), over all frames of all scored trials:

- ``MAE = sum|e| / N``; ``cMAE`` the same after removing each trial's mean error (its bias);
  ``RMSE = sqrt(sum e^2 / N)``; ``N`` the frame count, so longer trials weigh more;
- ``r``: Pearson correlation of prediction and reference over the concatenated frames of all
  trials (between-trial offsets count), combined exactly from per-trial moments;
  ``r_trial_mean`` is the plain mean of the per-trial correlations, for comparison;
- ``r_unreliable`` (Table B1's dagger): the *median per-trial* reference range of motion
  (max - min within a trial) is below 15 degrees. Per trial, not pooled: pooling would count
  offsets between subjects as motion and let one wide trial hide many flat ones.

Summary rows: the OpenCap-matched mean is the plain mean of per-channel MAE / cMAE / RMSE / r
over the ``MATCHED_15`` channels present; the clinical mean does the same over every scored
channel whose role is clinical (the paper's 25-DOF row for SOMA). Intervals come from a
bootstrap over subjects (resampled with replacement), vectorised as a matrix product of draw
multiplicities with per-subject sums (``core.calibration.validation.bootstrap``).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from core.calibration.validation.scoring import ChannelScore, TrialScore

#: Table B1's upper block: the fifteen channels with a direct OpenCap Monocular counterpart.
MATCHED_15 = ("ankle_angle_r", "ankle_angle_l", "knee_angle_r", "knee_angle_l", "hip_flexion_r",
              "hip_flexion_l", "hip_adduction_r", "hip_adduction_l", "hip_rotation_r",
              "hip_rotation_l", "pelvis_tilt", "pelvis_list", "lumbar_extension", "lumbar_bending",
              "lumbar_rotation")
#: Below this median per-trial reference range of motion (degrees) a correlation is flagged.
ROM_UNRELIABLE_DEG = 15.0


@dataclass(frozen=True, slots=True)
class ChannelMetrics:
    """Pooled accuracy of one channel over a set of trials (degrees; see module docstring)."""

    name: str
    n_trials: int
    n_frames: int
    mae: float
    cmae: float
    rmse: float
    bias: float  # frame-weighted mean error
    r: float  # pooled over all frames
    r_trial_mean: float  # mean of per-trial r
    rom_median: float  # median per-trial reference range
    r_unreliable: bool
    mae_trial_sd: float  # SD of the per-trial MAEs (outliers show here)


def _pool(name: str, scores: Sequence[ChannelScore]) -> ChannelMetrics:
    n = np.array([s.n for s in scores], dtype=np.float64)
    N = float(n.sum())
    mp = np.array([s.mean_pred for s in scores])
    mr = np.array([s.mean_ref for s in scores])
    gp, gr = float(n @ mp) / N, float(n @ mr) / N
    spp = sum(s.ss_pred for s in scores) + float(n @ (mp - gp) ** 2)
    srr = sum(s.ss_ref for s in scores) + float(n @ (mr - gr) ** 2)
    spr = sum(s.sp for s in scores) + float(n @ ((mp - gp) * (mr - gr)))
    den = math.sqrt(spp * srr)
    trial_r = [s.r for s in scores if not math.isnan(s.r)]
    rom = float(np.median([s.range_ref for s in scores]))
    maes = np.array([s.mae for s in scores])
    return ChannelMetrics(
        name=name, n_trials=len(scores), n_frames=int(N),
        mae=sum(s.sum_abs for s in scores) / N,
        cmae=sum(s.sum_abs_centred for s in scores) / N,
        rmse=math.sqrt(sum(s.sum_sq for s in scores) / N),
        bias=sum(s.bias * s.n for s in scores) / N,
        r=spr / den if den > 0 else math.nan,
        r_trial_mean=float(np.mean(trial_r)) if trial_r else math.nan,
        rom_median=rom, r_unreliable=rom < ROM_UNRELIABLE_DEG,
        mae_trial_sd=float(maes.std(ddof=1)) if len(maes) > 1 else 0.0,
    )


def _channel_metrics(scores: Iterable[TrialScore], names: Sequence[str]) -> dict[str, ChannelMetrics]:
    per: dict[str, list[ChannelScore]] = {n: [] for n in names}
    for ts in scores:
        for name, cs in ts.channels.items():
            if name in per:
                per[name].append(cs)
    return {n: _pool(n, s) for n, s in per.items() if s}


@dataclass(frozen=True, slots=True)
class Summary:
    """Plain means of per-channel metrics over ``channels`` (a summary row of Table B1)."""

    channels: tuple[str, ...]
    mae: float
    cmae: float
    rmse: float
    r: float  # mean over the channels whose r is defined


def _summary(metrics: Mapping[str, ChannelMetrics], names: Iterable[str]) -> Summary:
    chosen = tuple(n for n in names if n in metrics)
    if not chosen:
        return Summary((), math.nan, math.nan, math.nan, math.nan)
    rs = [metrics[n].r for n in chosen if not math.isnan(metrics[n].r)]
    return Summary(chosen, float(np.mean([metrics[n].mae for n in chosen])),
                   float(np.mean([metrics[n].cmae for n in chosen])),
                   float(np.mean([metrics[n].rmse for n in chosen])),
                   float(np.mean(rs)) if rs else math.nan)
