"""Body-model estimators: MediaPipe Pose (CPU default), ONNX models, and the landmark rig.

``create_estimator(spec)`` builds one from a short text spec, the form the worker process and
the command line pass around:

- ``mediapipe`` (default, live): MediaPipe Pose ``full`` through the body-model fit (``core.bodyfit``);
- ``mediapipe:MODEL`` with MODEL ``lite``, ``full`` or ``heavy``; ``mediapipe:rig`` or
  ``mediapipe:MODEL:rig``: the landmark rig instead of the fit (``core.rig``); ``:focal=F``:
  the fit's focal length as F x the image's longer side (default 0.9); ``mediapipe:full+heavy``:
  both models on every frame, one fit on their combined landmarks (offline only:
  ``mediapipe_ensemble``; the default of ``service process`` in its offline mode,
  ``OFFLINE_ESTIMATOR``);
- ``onnx:PATH/TO/MANIFEST.json``: any ONNX body model.
"""

from __future__ import annotations

from service.capture.estimators.base import Estimator, EstimatorError
from service.estimator_spec import EstimatorSpecError, parse_mediapipe, parse_mediapipe_spec

__all__ = ["DEFAULT_ESTIMATOR", "OFFLINE_ESTIMATOR", "Estimator", "EstimatorError", "create_estimator",
           "default_estimator", "parse_mediapipe"]

DEFAULT_ESTIMATOR = "mediapipe"
#: ``service process``'s default in its offline mode: two models' mean image landmarks are a
#: better 2D observation than either alone (docs/bodyfit.md, "Two MediaPipe models, one fit");
#: about 2.4 x the time of ``mediapipe``, which offline work can spend and the live worker cannot
OFFLINE_ESTIMATOR = "mediapipe:full+heavy"


def default_estimator(mode: str) -> str:
    """The estimator spec a whole-file run uses unless told: ``OFFLINE_ESTIMATOR`` for the
    ``offline`` mode, ``DEFAULT_ESTIMATOR`` (the live worker's) for ``live``."""
    return OFFLINE_ESTIMATOR if mode == "offline" else DEFAULT_ESTIMATOR


def create_estimator(spec: str = DEFAULT_ESTIMATOR) -> Estimator:
    """Build the estimator ``spec`` names; raises ``EstimatorError`` with the reason."""
    kind, _, arg = spec.partition(":")
    if kind == "mediapipe":
        try:
            mp = parse_mediapipe_spec(arg)
        except EstimatorSpecError as e:
            raise EstimatorError(str(e)) from None
        if mp.rig:
            from service.capture.estimators.mediapipe import MediaPipePoseEstimator
            return MediaPipePoseEstimator(model=mp.model)
        if len(mp.models) > 1:
            from service.capture.estimators.mediapipe_ensemble import MediaPipeEnsembleFitEstimator
            return MediaPipeEnsembleFitEstimator(models=mp.models, focal_factor=mp.focal_factor)
        from service.capture.estimators.mediapipe_fit import MediaPipeFitEstimator
        return MediaPipeFitEstimator(model=mp.model, focal_factor=mp.focal_factor)
    if kind == "onnx" and arg:
        from service.capture.estimators.onnx.estimator import OnnxEstimator
        return OnnxEstimator(arg)
    raise EstimatorError(f"unknown estimator {spec!r}: expected 'mediapipe[:lite|full|heavy][:rig]', "
                         f"'mediapipe:full+heavy' (offline) or 'onnx:MANIFEST.json'")
