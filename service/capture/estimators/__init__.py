"""Body-model estimators: MediaPipe Pose (CPU default), ONNX models, and the landmark rig.

``create_estimator(spec)`` builds one from a short text spec, the form the worker process and
the command line pass around:

- ``mediapipe`` (default): MediaPipe Pose ``full`` through the body-model fit (``core.bodyfit``);
- ``mediapipe:MODEL`` with MODEL ``lite``, ``full`` or ``heavy``; ``mediapipe:rig`` or
  ``mediapipe:MODEL:rig``: the landmark rig instead of the fit (``core.rig``);
- ``onnx:PATH/TO/MANIFEST.json``: any ONNX body model.
"""

from __future__ import annotations

from service.capture.estimators.base import Estimator, EstimatorError

__all__ = ["DEFAULT_ESTIMATOR", "Estimator", "EstimatorError", "create_estimator", "parse_mediapipe"]

DEFAULT_ESTIMATOR = "mediapipe"


def create_estimator(spec: str = DEFAULT_ESTIMATOR) -> Estimator:
    """Build the estimator ``spec`` names; raises ``EstimatorError`` with the reason."""
    kind, _, arg = spec.partition(":")
    if kind == "mediapipe":
        model, rig = parse_mediapipe(arg)
        if rig:
            from service.capture.estimators.mediapipe import MediaPipePoseEstimator
            return MediaPipePoseEstimator(model=model)
        from service.capture.estimators.mediapipe_fit import MediaPipeFitEstimator
        return MediaPipeFitEstimator(model=model)
    if kind == "onnx" and arg:
        from service.capture.estimators.onnx.estimator import OnnxEstimator
        return OnnxEstimator(arg)
    raise EstimatorError(f"unknown estimator {spec!r}: expected 'mediapipe[:lite|full|heavy][:rig]' "
                         f"or 'onnx:MANIFEST.json'")


def parse_mediapipe(arg: str) -> tuple[str, bool]:
    """The part of a ``mediapipe:...`` spec after the colon -> (model, use the rig)."""
    parts = [p for p in arg.split(":") if p] if arg else []
    models = [p for p in parts if p in ("lite", "full", "heavy")]
    rigs = [p for p in parts if p in ("rig", "fit")]
    if len(parts) != len(models) + len(rigs) or len(models) > 1 or len(rigs) > 1:
        raise EstimatorError(f"unknown estimator 'mediapipe:{arg}': expected 'mediapipe', "
                             f"'mediapipe:lite|full|heavy', optionally followed by ':rig' or ':fit'")
    return (models[0] if models else "full"), rigs == ["rig"]
