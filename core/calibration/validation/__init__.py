"""Held-out accuracy of calibration tables: scoring, pooled metrics, subject bootstrap, reports.

The validation protocol of the paper (section 2.4, Appendix B): every trial is scored against
a table that never saw its subject (leave-one-subject-out, ``evaluate_loso``), or against one
fixed table (``evaluate_table``, e.g. a shipped one). Pure computation: no files, no clock
(pass ``clock=time.perf_counter`` to get phase timings), deterministic for a given seed.

Scoring one trial (``score_trial``): the table's angles from ``extract_batch`` (the deployed
filter, Butterworth 6 Hz, unless ``filter`` says otherwise), the reference resampled at the
recording's times shifted by the trial's alignment (``core.calibration.fitting.align_trial``; 0 when
alignment is off), and per channel present in both the errors ``e = prediction - reference``
(degrees) over the frames where both are finite.

The metrics are defined in ``metrics``.

Modules: ``scoring`` (one trial), ``metrics`` (pooled per channel, summary rows), ``bootstrap``
(subject intervals), ``evaluation`` (``Evaluation``, ``summarise``), ``evaluate`` (the fixed-table
and leave-one-subject-out protocols), ``comparison`` (paired), ``report`` (Markdown, CSV).
"""

from __future__ import annotations

from core.calibration.validation.bootstrap import Bootstrap, Interval
from core.calibration.validation.comparison import ChannelComparison, Comparison, compare
from core.calibration.validation.evaluate import Fitter, evaluate_loso, evaluate_table
from core.calibration.validation.evaluation import Evaluation, Fold, summarise
from core.calibration.validation.metrics import MATCHED_15, ROM_UNRELIABLE_DEG, ChannelMetrics, Summary
from core.calibration.validation.report import (
    comparison_csv,
    comparison_markdown,
    to_csv,
    to_markdown,
    trials_csv,
)
from core.calibration.validation.scoring import ChannelScore, TrialScore, score_trial

__all__ = [
    "MATCHED_15",
    "ROM_UNRELIABLE_DEG",
    "Bootstrap",
    "ChannelComparison",
    "ChannelMetrics",
    "ChannelScore",
    "Comparison",
    "Evaluation",
    "Fitter",
    "Fold",
    "Interval",
    "Summary",
    "TrialScore",
    "compare",
    "comparison_csv",
    "comparison_markdown",
    "evaluate_loso",
    "evaluate_table",
    "score_trial",
    "summarise",
    "to_csv",
    "to_markdown",
    "trials_csv",
]
