"""What an ``--estimator`` spec names, shared by the capture side and the server's provenance.

``mediapipe[:lite|full|heavy][:rig|:fit][:focal=F]`` (default: full through the body-model fit;
``focal=F``: the fit's focal length as F x the image's longer side, default 0.9),
``mediapipe:A+B`` (two models on every frame, one fit: ``ensemble_landmarks``; offline only) or
``onnx:MANIFEST.json``; ``service.capture.estimators.create_estimator`` builds them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["DEFAULT_FOCAL_FACTOR", "MEDIAPIPE_MODELS", "EstimatorSpecError", "MediaPipeSpec",
           "parse_mediapipe", "parse_mediapipe_spec"]

MEDIAPIPE_MODELS = ("lite", "full", "heavy")
DEFAULT_FOCAL_FACTOR = 0.9
_FOCAL_RANGE = (0.2, 5.0)  # from about 150 degrees across the longer side to about 11


class EstimatorSpecError(ValueError):
    """An estimator spec that names nothing this project can build."""


@dataclass(frozen=True, slots=True)
class MediaPipeSpec:
    """A parsed ``mediapipe:...`` spec."""

    model: str = "full"  # or "A+B": two models, the fit on both (an ensemble, offline only)
    rig: bool = False
    focal_factor: float = DEFAULT_FOCAL_FACTOR

    @property
    def models(self) -> tuple[str, ...]:
        """The landmark models the spec runs on every frame (two for an ensemble)."""
        return tuple(self.model.split("+"))


def _is_models(part: str) -> bool:
    names = part.split("+")
    return len(names) <= 2 and len(set(names)) == len(names) and all(n in MEDIAPIPE_MODELS for n in names)


def parse_mediapipe_spec(arg: str) -> MediaPipeSpec:
    """The part of a ``mediapipe:...`` spec after the colon (see module docstring)."""
    parts = [p for p in arg.split(":") if p] if arg else []
    models = [p for p in parts if _is_models(p)]
    rigs = [p for p in parts if p in ("rig", "fit")]
    focals = [p for p in parts if p.startswith("focal=")]
    if len(parts) != len(models) + len(rigs) + len(focals) or max(len(models), len(rigs), len(focals)) > 1:
        raise EstimatorSpecError(f"unknown estimator 'mediapipe:{arg}': expected 'mediapipe', "
                                 f"'mediapipe:lite|full|heavy', optionally followed by ':rig' or ':fit' "
                                 f"and ':focal=F' (F x the image's longer side), or two models "
                                 f"'mediapipe:full+heavy' (offline)")
    focal = DEFAULT_FOCAL_FACTOR
    if focals:
        text = focals[0].removeprefix("focal=")
        try:
            focal = float(text)
        except ValueError:
            focal = math.nan
        if not _FOCAL_RANGE[0] <= focal <= _FOCAL_RANGE[1]:
            raise EstimatorSpecError(f"mediapipe:{arg}: focal: expected a factor of the image's longer "
                                     f"side in [{_FOCAL_RANGE[0]:g}, {_FOCAL_RANGE[1]:g}], got {text!r}")
    rig = rigs == ["rig"]
    if rig and focals:
        raise EstimatorSpecError(f"mediapipe:{arg}: focal applies to the body-model fit, not to the rig")
    spec = MediaPipeSpec(model=models[0] if models else "full", rig=rig, focal_factor=focal)
    if rig and len(spec.models) > 1:
        raise EstimatorSpecError(f"mediapipe:{arg}: two models are fitted together, not read by the rig")
    return spec


def parse_mediapipe(arg: str) -> tuple[str, bool]:
    """``(model, use the rig)`` of a ``mediapipe:...`` spec (see ``parse_mediapipe_spec``)."""
    spec = parse_mediapipe_spec(arg)
    return spec.model, spec.rig
