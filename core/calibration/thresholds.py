"""When held-out accuracy earns a channel clinical output: ``ValidationThresholds``, stated once.

A fitted table is ``validated`` (clinical, ``core.tables.CLINICAL_STATUSES``) only when its
held-out (leave-one-subject-out) evaluation covers at least ``min_subjects`` subjects and at
least one clinical channel passes; a clinical channel passes when, on every side, its pooled
held-out metrics (``core.calibration.validation.metrics``) meet

- ``MAE <= max_mae_deg`` (default 5 degrees),
- ``r >= min_r`` (default 0.8); an undefined ``r`` (constant reference or prediction) fails,
  and a flagged one (``r_unreliable``, small range of motion) is held to the same bound: a
  channel whose motion the evaluation cannot show being tracked has not earned clinical
  numbers, however small its MAE (a constant prediction of a small-range channel has a small
  MAE too: references paired with the wrong recordings pass the MAE bound on such channels).

A channel that fails is demoted to ``informational`` (both sides of a bilateral pair: a table
has one role per pair); the others stay clinical.

Why these numbers: 5 degrees is the error commonly reported between two raters measuring the
same joint with a goniometer, and about what published single-camera systems reach (OpenCap
Monocular: 4.8 degrees MAE over its 15 matched channels): an error above it is larger than the
clinical measurement the output would stand in for. ``r >= 0.8`` is the lower bound of the
``strong`` accuracy regime the fit writes (``core.calibration.fitting.document``), below which
the curve's shape is not reliably tracked. Three subjects is the smallest leave-one-subject-out
evaluation in which every fold's table is fitted on more than one subject, so a fit on one
subject or one trial can never be validated; it is a floor, not evidence of sufficiency (the
report's subject-bootstrap interval says how precise the numbers are). There is no frame
minimum: frames within a trial are strongly autocorrelated, so their count is not evidence;
subjects are the unit (the bootstrap resamples them too).

A table that fails stays ``uncalibrated`` (``core.calibration.fitting.acceptance`` applies the
rule to a fit). Pure data and arithmetic, importing nothing from the project, so that
``core.tables`` applies the same rule when it loads a ``validated`` table (a hand-edited file
cannot claim numbers it did not earn); that is why it lives here and not in ``validation/``,
whose package imports ``core.tables``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

__all__ = ["DEFAULT_THRESHOLDS", "ValidationThresholds"]


@dataclass(frozen=True, slots=True)
class ValidationThresholds:
    """Held-out acceptance thresholds (module docstring): degrees, Pearson r, a subject count."""

    max_mae_deg: float = 5.0
    min_r: float = 0.8
    min_subjects: int = 3

    def __post_init__(self) -> None:
        if not (math.isfinite(self.max_mae_deg) and self.max_mae_deg > 0):
            raise ValueError(f"max_mae_deg: expected degrees > 0, got {self.max_mae_deg!r}")
        if not (math.isfinite(self.min_r) and -1.0 < self.min_r <= 1.0):
            raise ValueError(f"min_r: expected a correlation in (-1, 1], got {self.min_r!r}")
        n = self.min_subjects
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"min_subjects: expected an integer >= 1, got {n!r}")

    def as_dict(self) -> dict[str, float | int]:
        """The thresholds as a table's ``provenance.acceptance.thresholds`` records them."""
        return asdict(self)

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any]) -> ValidationThresholds:
        """Read recorded thresholds; missing keys take the defaults. ``ValueError`` names the key."""
        unknown = sorted(set(data) - set(cls.__dataclass_fields__))
        if unknown:
            raise ValueError(f"unknown threshold(s) {unknown}; allowed: {sorted(cls.__dataclass_fields__)}")
        for key, value in data.items():
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ValueError(f"{key}: expected a number, got {value!r}")
        return cls(**dict(data))

    def describe(self) -> str:
        """One line: ``MAE <= 5 deg and r >= 0.8 per channel, >= 3 held-out subjects``."""
        return (f"MAE <= {self.max_mae_deg:g} deg and r >= {self.min_r:g} per channel, "
                f">= {self.min_subjects} held-out subjects")

    def channel_failures(self, heldout: Mapping[str, float | bool] | None) -> list[str]:
        """Why one output channel's held-out ``{mae_deg, r, r_unreliable, ...}`` (a table's
        ``heldout`` entry) fails; empty when it passes."""
        if heldout is None:
            return ["no held-out score"]
        reasons: list[str] = []
        mae = heldout.get("mae_deg")
        if mae is None or not math.isfinite(mae):
            reasons.append("no held-out MAE")
        elif mae > self.max_mae_deg:
            reasons.append(f"MAE {mae:.4g} > {self.max_mae_deg:g} deg")
        r = heldout.get("r")
        flag = " (reference range < 15 deg)" if heldout.get("r_unreliable") else ""
        if r is None or not math.isfinite(r):
            reasons.append("r undefined (constant reference or prediction)")
        elif r < self.min_r:
            reasons.append(f"r {r:.4g} < {self.min_r:g}{flag}")
        return reasons

    def evaluation_failures(self, subjects: object) -> list[str]:
        """Why an evaluation over ``subjects`` held-out subjects is not adequate (empty: it is)."""
        if isinstance(subjects, bool) or not isinstance(subjects, int):
            return ["number of held-out subjects not stated (provenance.metrics.subjects)"]
        if subjects < self.min_subjects:
            return [f"{subjects} held-out subjects < {self.min_subjects}"]
        return []


DEFAULT_THRESHOLDS = ValidationThresholds()
