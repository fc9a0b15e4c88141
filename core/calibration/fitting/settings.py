"""The settings of ``fit_table`` (``FitSettings``) and how ridge inputs are scaled (``Scale``)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

Scale = Literal["target", "column"]


@dataclass(frozen=True, slots=True)
class FitSettings:
    """Settings of ``fit_table``.

    ``align_step_s``: grid step of ``core.calibration.trials.find_shift`` before its bounded refinement
    (None: its default, the finer sample interval; slower, same optimum on smooth motion).
    ``ridge_lambdas`` act on standardised components, ``ridge_scale`` says how (``ridge_fit``);
    ``search_lambda``: the penalty of the phase-2 objective (the deployed model is penalised
    too, so the search should not reward cancelling weights the final fit will not keep);
    ``lambda_rule`` ``"tolerance"`` takes the largest lambda whose inner-CV mean squared
    error is at most ``lambda_tolerance`` (relative) above the best one's, ``"min"`` the
    best one. ``inner_folds``: folds over subjects (fewer subjects: leave-one-subject-out).
    ``search_frames``: frames per joint (pooled over sides) drawn for phases 1-2;
    ``tilt_step_deg``: the finest step of the axis search. ``tilt_tolerance``: relative phase-2
    residual within which the smaller tilt of an axis wins; ``candidate_tolerance``: within
    which, between twist-axis candidates, the one with the larger phase-1 ``|r|`` wins (1 %
    of the mean squared error, about 0.5 % of the RMSE, is below any clinical relevance).
    """

    max_tilt_deg: float = 15.0
    align_window_s: float = 0.5
    align: bool = True
    align_step_s: float | None = 0.025
    ridge_lambdas: tuple[float, ...] = (0, 1e-3, 1e-2, 1e-1, 1, 10, 100)
    lambda_rule: Literal["tolerance", "min"] = "tolerance"
    lambda_tolerance: float = 0.01
    ridge_scale: Scale = "target"
    search_lambda: float = 1e-3
    inner_folds: int = 3
    search_frames: int = 20000
    tilt_step_deg: float = 0.25
    tilt_tolerance: float = 1e-3
    candidate_tolerance: float = 1e-2
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0.0 <= self.max_tilt_deg <= 45.0:
            raise ValueError(f"max_tilt_deg: expected 0 to 45 degrees, got {self.max_tilt_deg!r}")
        if not (math.isfinite(self.align_window_s) and self.align_window_s >= 0):
            raise ValueError(f"align_window_s: expected seconds >= 0, got {self.align_window_s!r}")
        step = self.align_step_s
        if step is not None and not (math.isfinite(step) and step > 0):
            raise ValueError(f"align_step_s: expected seconds > 0 or None, got {step!r}")
        lams = self.ridge_lambdas
        if not lams or not all(math.isfinite(v) and v >= 0 for v in lams):
            raise ValueError(f"ridge_lambdas: expected finite values >= 0, got {lams!r}")
        if self.lambda_rule not in ("tolerance", "min"):
            raise ValueError(f"lambda_rule: expected 'tolerance' or 'min', got {self.lambda_rule!r}")
        if self.ridge_scale not in ("target", "column"):
            raise ValueError(f"ridge_scale: expected 'target' or 'column', got {self.ridge_scale!r}")
        if not (math.isfinite(self.search_lambda) and self.search_lambda >= 0):
            raise ValueError(f"search_lambda: expected a finite value >= 0, got {self.search_lambda!r}")
        if not 0.0 <= self.lambda_tolerance < 1.0:
            raise ValueError(f"lambda_tolerance: expected 0 to 1, got {self.lambda_tolerance!r}")
        if self.inner_folds < 2:
            raise ValueError(f"inner_folds: expected at least 2, got {self.inner_folds!r}")
        if self.search_frames < 100:
            raise ValueError(f"search_frames: expected at least 100, got {self.search_frames!r}")
        if not 0.0 < self.tilt_step_deg <= 5.0:
            raise ValueError(f"tilt_step_deg: expected 0 to 5 degrees, got {self.tilt_step_deg!r}")
        for name in ("tilt_tolerance", "candidate_tolerance"):
            value = getattr(self, name)
            if not 0.0 <= value < 1.0:
                raise ValueError(f"{name}: expected 0 to 1, got {value!r}")
