"""The two protocols: one fixed table scored on every trial (``evaluate_table``) and
leave-one-subject-out fitting and scoring (``evaluate_loso``)."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import replace
from typing import Protocol

from core.calibration.fitting.alignment import align_trial
from core.calibration.fitting.assembly import fit_table
from core.calibration.fitting.settings import FitSettings
from core.calibration.trials import Trial
from core.calibration.validation.bootstrap import _natural_key
from core.calibration.validation.evaluation import Evaluation, Fold, summarise
from core.calibration.validation.scoring import TrialScore, score_trial
from core.filters import FilterSpec
from core.tables import Channel, Skeleton, Table

Clock = Callable[[], float]
_DEFAULT_FIT = FitSettings()


class _Fitted(Protocol):
    @property
    def table(self) -> Table: ...


class Fitter(Protocol):
    """What ``evaluate_loso`` calls per fold; ``core.calibration.fitting.fit_table`` is one."""

    def __call__(self, trials: Sequence[Trial], skeleton: Skeleton, *, template: str,
                 settings: FitSettings, table_id: str) -> _Fitted: ...


def _check_trials(trials: Sequence[Trial]) -> None:
    if not trials:
        raise ValueError("no trials to evaluate")
    ids = [t.spec.id for t in trials]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise ValueError(f"trial id(s) {dup} appear more than once")


def _filter_text(filter: FilterSpec | None) -> str:
    spec = filter or FilterSpec()
    return f"butterworth {spec.cutoff_hz:g} Hz" if spec.kind == "butterworth" else spec.kind


def _tick(clock: Clock | None) -> float:
    return clock() if clock is not None else 0.0


def evaluate_table(
    trials: Sequence[Trial], table: Table, *, filter: FilterSpec | None = None, align: bool = True,
    align_window_s: float = 0.5, bootstrap: int = 20000, seed: int = 0, clock: Clock | None = None,
) -> Evaluation:
    """Score one fixed ``table`` on every trial (no fitting), e.g. a shipped table.

    ``align``: shift each trial's reference by ``core.calibration.fitting.align_trial`` (searched within
    ``+-align_window_s`` seconds); otherwise no shift. With a ``clock`` (seconds, e.g.
    ``time.perf_counter``), ``timings`` holds ``align``, ``score`` (extraction and errors),
    ``summarise`` (pooling and bootstrap) and ``total``.
    """
    _check_trials(trials)
    t0 = _tick(clock)
    align_s = score_s = 0.0
    scores = []
    for trial in trials:
        ta = _tick(clock)
        shift = _align(trial, table, align_window_s) if align else 0.0
        tb = _tick(clock)
        scores.append(score_trial(trial, table, filter=filter, shift_s=shift))
        align_s, score_s = align_s + tb - ta, score_s + _tick(clock) - tb
    settings = {"table": f"{table.id} v{table.version} ({table.status})", "filter": _filter_text(filter),
                "alignment": f"per trial within +-{align_window_s:g} s" if align else "off"}
    tb = _tick(clock)
    ev = summarise(scores, channels=table.channels, label=table.id, mode="fixed",
                   bootstrap=bootstrap, seed=seed, settings=settings)
    if clock is None:
        return ev
    t1 = clock()
    timings = {"align": align_s, "score": score_s, "summarise": t1 - tb, "total": t1 - t0}
    return _with_timings(ev, timings)


def evaluate_loso(
    trials: Sequence[Trial], skeleton: Skeleton, *, fit: Fitter = fit_table,
    settings: FitSettings = _DEFAULT_FIT, template: str = "soma_gemx",
    filter: FilterSpec | None = None, bootstrap: int = 20000, seed: int = 0,
    clock: Clock | None = None,
) -> Evaluation:
    """Leave-one-subject-out: per subject, ``fit`` a table on the other subjects' trials only
    and score that subject's trials with it; every trial is scored exactly once.

    ``fit`` is called as ``fit(train, skeleton, template=, settings=, table_id="loso_<subject>")``;
    ``settings.align`` / ``align_window_s`` also govern the held-out trials' alignment
    (``core.calibration.fitting.align_trial`` against the fold's table). With a ``clock``, ``timings``
    adds ``fit`` (all folds; each ``Fold.fit_s``) to ``evaluate_table``'s phases.
    """
    _check_trials(trials)
    subjects = sorted({str(t.spec.subject) for t in trials}, key=_natural_key)
    if len(subjects) < 2:
        raise ValueError(f"leave-one-subject-out needs at least two subjects, got {subjects}")
    t0 = _tick(clock)
    folds: list[Fold] = []
    by_id: dict[str, TrialScore] = {}
    channels: dict[str, Channel] = {}  # the union over the folds' tables, in first-seen order
    fit_total = align_s = score_s = 0.0
    for subject in subjects:
        train = [t for t in trials if str(t.spec.subject) != subject]
        test = [t for t in trials if str(t.spec.subject) == subject]
        ta = _tick(clock)
        table = fit(train, skeleton, template=template, settings=settings,
                    table_id=f"loso_{_safe(subject)}").table
        fit_s = _tick(clock) - ta
        fit_total += fit_s
        channels |= {c.name: c for c in table.channels if c.name not in channels}
        for trial in test:
            ta = _tick(clock)
            shift = _align(trial, table, settings.align_window_s) if settings.align else 0.0
            tb = _tick(clock)
            by_id[trial.spec.id] = score_trial(trial, table, filter=filter, shift_s=shift)
            align_s, score_s = align_s + tb - ta, score_s + _tick(clock) - tb
        folds.append(Fold(subject=subject,
                          train_subjects=tuple(sorted({str(t.spec.subject) for t in train},
                                                      key=_natural_key)),
                          train_trials=tuple(t.spec.id for t in train),
                          test_trials=tuple(t.spec.id for t in test), table_id=table.id,
                          fit_s=fit_s if clock is not None else None))
    scores = [by_id[t.spec.id] for t in trials]
    described = {
        "template": template, "filter": _filter_text(filter),
        "alignment": f"per trial within +-{settings.align_window_s:g} s" if settings.align else "off",
        "fit settings": repr(settings),
    }
    tb = _tick(clock)
    ev = summarise(scores, channels=tuple(channels.values()), label=f"LOSO ({template})", mode="loso",
                   folds=folds, bootstrap=bootstrap, seed=seed, settings=described)
    if clock is None:
        return ev
    t1 = clock()
    timings = {"fit": fit_total, "align": align_s, "score": score_s, "summarise": t1 - tb,
               "total": t1 - t0}
    return _with_timings(ev, timings)


def _align(trial: Trial, table: Table, window_s: float) -> float:
    return float(align_trial(trial, table, window_s=window_s))


def _safe(subject: str) -> str:
    return "".join(ch if ch.isalnum() else "_" for ch in subject.lower())


def _with_timings(ev: Evaluation, timings: Mapping[str, float]) -> Evaluation:
    return replace(ev, timings=dict(timings))
