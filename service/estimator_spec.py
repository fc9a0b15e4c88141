"""What an ``--estimator`` spec names, shared by the capture side and the server's provenance.

``mediapipe[:lite|full|heavy][:rig|:fit]`` (default: full through the body-model fit) or
``onnx:MANIFEST.json``; ``service.capture.estimators.create_estimator`` builds them.
"""

from __future__ import annotations

__all__ = ["MEDIAPIPE_MODELS", "EstimatorSpecError", "parse_mediapipe"]

MEDIAPIPE_MODELS = ("lite", "full", "heavy")


class EstimatorSpecError(ValueError):
    """An estimator spec that names nothing this project can build."""


def parse_mediapipe(arg: str) -> tuple[str, bool]:
    """The part of a ``mediapipe:...`` spec after the colon -> (model, use the rig)."""
    parts = [p for p in arg.split(":") if p] if arg else []
    models = [p for p in parts if p in MEDIAPIPE_MODELS]
    rigs = [p for p in parts if p in ("rig", "fit")]
    if len(parts) != len(models) + len(rigs) or len(models) > 1 or len(rigs) > 1:
        raise EstimatorSpecError(f"unknown estimator 'mediapipe:{arg}': expected 'mediapipe', "
                                 f"'mediapipe:lite|full|heavy', optionally followed by ':rig' or ':fit'")
    return (models[0] if models else "full"), rigs == ["rig"]
