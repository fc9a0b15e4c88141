"""An evaluation: every trial's score with its pooled metrics, summaries, bootstrap and folds
(``Evaluation``, built by ``summarise``), and what a table's provenance records of it."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

from core.calibration.validation.bootstrap import Bootstrap, Interval, _bootstrap, _natural_key
from core.calibration.validation.metrics import (
    MATCHED_15,
    ChannelMetrics,
    Summary,
    _channel_metrics,
    _summary,
)
from core.calibration.validation.scoring import TrialScore
from core.tables import Channel


@dataclass(frozen=True, slots=True)
class Fold:
    """One LOSO fold: the held-out ``subject``, who trained its table, what it scored."""

    subject: str
    train_subjects: tuple[str, ...]
    train_trials: tuple[str, ...]
    test_trials: tuple[str, ...]
    table_id: str
    fit_s: float | None = None


@dataclass(frozen=True, slots=True)
class Evaluation:
    """Scores of every trial and their pooled metrics (build with ``summarise``)."""

    label: str
    mode: Literal["loso", "fixed"]
    scores: tuple[TrialScore, ...]
    channels: tuple[Channel, ...]  # in table order; roles say which are clinical
    folds: tuple[Fold, ...]
    metrics: Mapping[str, ChannelMetrics]
    matched: Summary
    clinical: Summary
    bootstrap: Bootstrap | None
    by_activity: Mapping[str, Mapping[str, ChannelMetrics]]
    activity_summaries: Mapping[str, tuple[Summary, Summary]]  # (matched, clinical)
    settings: Mapping[str, str] = field(default_factory=dict)
    timings: Mapping[str, float] = field(default_factory=dict)

    @property
    def subjects(self) -> tuple[str, ...]:
        return tuple(sorted({s.subject for s in self.scores}, key=_natural_key))

    @property
    def trial_ids(self) -> tuple[str, ...]:
        return tuple(s.trial_id for s in self.scores)

    def heldout_for_channels(self) -> dict[str, dict[str, float | bool]]:
        """Channel name -> ``{mae_deg, cmae_deg, rmse_deg, r, r_unreliable}`` as a table's
        ``heldout`` stores it (rounded; ``r`` left out where undefined)."""
        out: dict[str, dict[str, float | bool]] = {}
        for name, m in self.metrics.items():
            entry: dict[str, float | bool] = {"mae_deg": round(m.mae, 3), "cmae_deg": round(m.cmae, 3),
                                              "rmse_deg": round(m.rmse, 3)}
            if not math.isnan(m.r):
                entry["r"] = round(m.r, 3)
            entry["r_unreliable"] = m.r_unreliable
            out[name] = entry
        return out

    def metrics_for_provenance(self) -> dict[str, Any]:
        """The ``provenance.metrics`` object of a table (keys as in ``soma_gemx.json``):
        ``mae_15dof_deg``, ``cmae_15dof_deg``, ``r_15dof``, ``mae_15dof_ci95_deg`` over the
        matched channels present, ``mae_<n>dof_deg`` etc. over the ``n`` clinical channels
        (``*_clinical*`` when ``n`` is 15), and the counts behind them."""
        def num(x: float) -> float | None:
            return None if math.isnan(x) else round(x, 3)

        m, c = self.matched, self.clinical
        tag = "clinical" if len(c.channels) == 15 else f"{len(c.channels)}dof"
        out: dict[str, Any] = {
            "mae_15dof_deg": num(m.mae), "cmae_15dof_deg": num(m.cmae), "rmse_15dof_deg": num(m.rmse),
            "r_15dof": num(m.r),
        }
        b = self.bootstrap

        def ci(iv: Interval | None) -> list[float] | None:
            if iv is None or math.isnan(iv.low) or math.isnan(iv.high):
                return None
            return [round(iv.low, 3), round(iv.high, 3)]

        out["mae_15dof_ci95_deg"] = ci(None if b is None else b.mae_matched)
        out.update({f"mae_{tag}_deg": num(c.mae), f"cmae_{tag}_deg": num(c.cmae), f"r_{tag}": num(c.r)})
        out[f"mae_{tag}_ci95_deg"] = ci(None if b is None else b.mae_clinical)
        out.update({
            "matched_channels": len(m.channels), "clinical_channels": len(c.channels),
            "subjects": len(self.subjects), "trials": len(self.scores), "folds": len(self.folds),
            "bootstrap_draws": 0 if b is None else b.draws, "bootstrap_seed": None if b is None else b.seed,
        })
        return {k: v for k, v in out.items() if v is not None}

    def validation_text(self) -> str:
        """One sentence for ``provenance.validation``."""
        what = ("Leave-one-subject-out, held-out subject scored" if self.mode == "loso"
                else f"Fixed table {self.label} scored on every trial")
        counts = sorted({m.n_trials for m in self.metrics.values()})
        n = "-".join(str(c) for c in counts[:: max(1, len(counts) - 1)])  # "90" or "60-90"
        return (f"{what}: {len(self.subjects)} subjects ({', '.join(self.subjects)}), "
                f"{len(self.scores)} trials, n = {n} trials per channel; "
                + "; ".join(f"{k} {v}" for k, v in self.settings.items())
                + "; metrics as defined in core/calibration/validation/metrics.py (pooled over frames)")


def summarise(
    scores: Sequence[TrialScore], *, channels: Sequence[Channel], label: str,
    mode: Literal["loso", "fixed"], folds: Sequence[Fold] = (), bootstrap: int = 20000,
    seed: int = 0, settings: Mapping[str, str] | None = None,
    timings: Mapping[str, float] | None = None,
) -> Evaluation:
    """Pool ``scores`` into an ``Evaluation`` (metrics, summaries, bootstrap, activities)."""
    names = [c.name for c in channels]
    clinical_names = [c.name for c in channels if c.role == "clinical"]
    metrics = _channel_metrics(scores, names)
    boot = _bootstrap(scores, [n for n in names if n in metrics], MATCHED_15, clinical_names,
                      bootstrap, seed)
    activities: dict[str, list[TrialScore]] = {}
    if any(s.activity is not None for s in scores):
        for s in scores:
            activities.setdefault(s.activity or "(none)", []).append(s)
    by_activity = {a: _channel_metrics(group, names) for a, group in activities.items()}
    return Evaluation(
        label=label, mode=mode, scores=tuple(scores), channels=tuple(channels), folds=tuple(folds),
        metrics=metrics, matched=_summary(metrics, MATCHED_15),
        clinical=_summary(metrics, clinical_names), bootstrap=boot, by_activity=by_activity,
        activity_summaries={a: (_summary(m, MATCHED_15), _summary(m, clinical_names))
                            for a, m in by_activity.items()},
        settings=dict(settings or {}), timings=dict(timings or {}),
    )
