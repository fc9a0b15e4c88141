"""Body-model estimators: MediaPipe Pose (CPU default), ONNX models, and the landmark rig.

``create_estimator(spec)`` builds one from a short text spec, the form the worker process and
the command line pass around: ``mediapipe`` (default) or ``onnx:PATH/TO/MANIFEST.json``.
"""

from __future__ import annotations

from service.capture.estimators.base import Estimator, EstimatorError

__all__ = ["DEFAULT_ESTIMATOR", "Estimator", "EstimatorError", "create_estimator"]

DEFAULT_ESTIMATOR = "mediapipe"


def create_estimator(spec: str = DEFAULT_ESTIMATOR) -> Estimator:
    """Build the estimator ``spec`` names; raises ``EstimatorError`` with the reason."""
    kind, _, arg = spec.partition(":")
    if kind == "mediapipe" and not arg:
        from service.capture.estimators.mediapipe import MediaPipePoseEstimator
        return MediaPipePoseEstimator()
    if kind == "onnx" and arg:
        from service.capture.estimators.onnx.estimator import OnnxEstimator
        return OnnxEstimator(arg)
    raise EstimatorError(f"unknown estimator {spec!r}: expected 'mediapipe' or 'onnx:MANIFEST.json'")
