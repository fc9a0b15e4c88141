"""Held-out alignment: a trial's reference time shift against a fitted table's predictions."""

from __future__ import annotations

import numpy as np

from core.calibration.trials import ALIGN_COORDINATES, Trial, find_shift
from core.extractor import extract_batch
from core.filters import FilterSpec
from core.tables import (
    Table,
)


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
