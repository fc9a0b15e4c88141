"""MediaPipe Pose through the body-model fit (the built-in default estimator).

MediaPipe's 2D image landmarks (precise) and world landmarks (a depth prior) are fitted every
frame by ``core.bodyfit.BodyFitter``: an articulated skeleton with per-person dimensions,
joint limits and continuity, seen through a pinhole camera. Its segment rotations use the
landmark rig's segment frames (``calibrations/skeletons/mediapipe_fit.json``) and are read by
the table ``calibrations/mediapipe_fit.json``. Unlike the rig, the fit places the pelvis in
the camera frame, so the root translation is known (metres from the camera).

Intrinsics: ``focal_factor x`` the image's longer side, principal point at the centre, unless
``camera`` is given (see ``core.bodyfit.solver.Camera.default``).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from core.bodyfit import BodyFitter, Camera, FitFrame, FitSettings, observation
from core.bodyfit.solver import Observation
from core.rig.landmark_rig import LANDMARKS, SEGMENTS, rig_confidence
from service.capture.estimators.mediapipe import Landmarks, MediaPipeLandmarker, _bad_image
from service.frames import ImageFrame, RotationFrame, StreamInfo

__all__ = ["LandmarkSource", "MediaPipeFitEstimator", "fit_info", "observation_of", "rotation_frame"]


class LandmarkSource(Protocol):
    """What the fit needs of a landmarker: ``MediaPipeLandmarker`` or two of them together
    (``mediapipe_ensemble.EnsembleLandmarker``)."""

    last_model_s: float | None

    @property
    def model_name(self) -> str: ...

    def detect(self, image: np.ndarray) -> Landmarks | None: ...

    def close(self) -> None: ...


def fit_info(model: str) -> StreamInfo:
    """The stream layout of the fit on MediaPipe's ``model``."""
    return StreamInfo(estimator=f"mediapipe-fit-{model}", skeleton="mediapipe_fit", table="mediapipe_fit",
                      segments=SEGMENTS, keypoint_names=LANDMARKS)


def observation_of(lm: Landmarks, *, camera: Camera | None = None, focal_factor: float = 0.9) -> Observation:
    """A fit observation from one frame of MediaPipe landmarks."""
    return observation(lm.image[:, :2], lm.world[:, :3], lm.world[:, 3], lm.image_size,
                       camera=camera, focal_factor=focal_factor)


def rotation_frame(info: StreamInfo, fit: FitFrame, lm: Landmarks, *, t: float, index: int = -1
                   ) -> RotationFrame:
    """The ring's frame for one fitted frame (keypoints: the image landmarks, for overlays)."""
    if not fit.valid:
        return RotationFrame.missing(info, t, fit.reason, index=index)
    return RotationFrame(info=info, t=t, R=fit.R, root=fit.root, keypoints=lm.image,
                         confidence=rig_confidence(lm.world[:, 3]), index=index)


class MediaPipeFitEstimator:
    """MediaPipe Pose (``model``) + the causal body-model fit; call from one thread only.
    ``landmarker``: another source of landmarks (then ``model`` only names the stream)."""

    def __init__(self, *, model: str = "full", max_width: int = 640, focal_factor: float = 0.9,
                 camera: Camera | None = None, settings: FitSettings | None = None,
                 landmarker: LandmarkSource | None = None) -> None:
        self.landmarker: LandmarkSource = (MediaPipeLandmarker(model=model, max_width=max_width)
                                           if landmarker is None else landmarker)
        self.focal_factor, self.camera = focal_factor, camera
        self.settings = settings
        self._fitter = BodyFitter(settings)
        self._info = fit_info(model)
        self.last_landmarks: Landmarks | None = None

    @property
    def info(self) -> StreamInfo:
        return self._info

    @property
    def model_name(self) -> str:
        return self.landmarker.model_name

    @property
    def last_model_s(self) -> float | None:
        return self.landmarker.last_model_s

    def estimate(self, frame: ImageFrame) -> RotationFrame:
        """The fitted skeleton's segment rotations for the person in ``frame`` (BGR)."""
        bad = _bad_image(frame.image)
        if bad:
            return RotationFrame.missing(self._info, frame.t, bad, index=frame.index)
        lm = self.landmarker.detect(frame.image)
        self.last_landmarks = lm
        if lm is None:
            self._fitter.reset()
            return RotationFrame.missing(self._info, frame.t, "no person found", index=frame.index)
        obs = observation_of(lm, camera=self.camera, focal_factor=self.focal_factor)
        fit = self._fitter.fit(frame.t, obs)
        return rotation_frame(self._info, fit, lm, t=frame.t, index=frame.index)

    def close(self) -> None:
        self.landmarker.close()

    def __enter__(self) -> MediaPipeFitEstimator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


