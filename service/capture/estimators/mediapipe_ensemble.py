"""Two MediaPipe models on every frame, one body-model fit on both (``mediapipe:full+heavy``).

MediaPipe's image landmarks are the fit's precise evidence and its world landmarks a depth prior
(``mediapipe_fit``). Run two landmark models on the same frame and their 2D errors are partly
independent, so their mean is a better 2D observation than either alone; their world landmarks
are not averaged: which model's depth prior is better differed from view to view on the
balancing trial (docs/bodyfit.md, "Two MediaPipe models"), so the first-named model's is kept
and the ensemble's depth prior stays that of the single-model fit. Visibility: the mean of both.

Offline only (``service process``, mode offline): two models per frame take about twice the
time of one, too slow for the live worker, whose ``estimate`` reports every frame missing with
the reason.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from core.bodyfit import Camera, FitSettings
from service.capture.estimators.base import EstimatorError
from service.capture.estimators.mediapipe import Landmarks, MediaPipeLandmarker
from service.capture.estimators.mediapipe_fit import MediaPipeFitEstimator
from service.frames import ImageFrame, RotationFrame

__all__ = ["EnsembleLandmarker", "MediaPipeEnsembleFitEstimator", "ensemble_landmarks"]

OFFLINE_ONLY = "two MediaPipe models (mediapipe:A+B) are for offline processing only: use `service process`"


def ensemble_landmarks(first: Landmarks | None, second: Landmarks | None) -> Landmarks | None:
    """One frame's combined observation: the mean of both models' image landmarks, ``first``'s
    world landmarks, the mean visibility; the one model's landmarks where the other found nobody."""
    if first is None or second is None:
        return second if first is None else first
    if first.image_size != second.image_size:
        raise ValueError(f"landmarks of different images: {first.image_size} and {second.image_size}")
    vis = (first.world[:, 3] + second.world[:, 3]) / 2
    image = (first.image[:, :2] + second.image[:, :2]) / 2
    return Landmarks(world=np.column_stack([first.world[:, :3], vis]), image=np.column_stack([image, vis]),
                     image_size=first.image_size)


class EnsembleLandmarker:
    """Two ``MediaPipeLandmarker`` graphs run on each image; ``detect`` returns the combination
    (``ensemble_landmarks``). One thread only."""

    def __init__(self, models: Sequence[str] = ("full", "heavy"), *, max_width: int = 640) -> None:
        if len(models) != 2 or models[0] == models[1]:
            raise EstimatorError(f"an ensemble needs two different MediaPipe models, got {list(models)}")
        first = MediaPipeLandmarker(model=models[0], max_width=max_width)
        try:
            second = MediaPipeLandmarker(model=models[1], max_width=max_width)
        except BaseException:
            first.close()
            raise
        self.landmarkers = (first, second)
        self.last_model_s: float | None = None  # both graphs together, last detect

    @property
    def model_name(self) -> str:
        """Both landmark models' file stems, e.g. ``pose_landmark_full+pose_landmark_heavy``."""
        return "+".join(m.model_name for m in self.landmarkers)

    def detect(self, image: np.ndarray) -> Landmarks | None:
        first, second = (m.detect(image) for m in self.landmarkers)
        times = [m.last_model_s for m in self.landmarkers]
        self.last_model_s = None if None in times else sum(t for t in times if t is not None)
        return ensemble_landmarks(first, second)

    def close(self) -> None:
        for m in self.landmarkers:
            m.close()


class MediaPipeEnsembleFitEstimator(MediaPipeFitEstimator):
    """The body-model fit on two MediaPipe models' combined landmarks; offline only (``service
    process`` fits ``landmarker.detect``'s output over the whole recording)."""

    offline_only = True  # ``service.cli.process`` refuses it in the live mode

    def __init__(self, *, models: Sequence[str] = ("full", "heavy"), max_width: int = 640,
                 focal_factor: float = 0.9, camera: Camera | None = None,
                 settings: FitSettings | None = None) -> None:
        super().__init__(model="+".join(models), focal_factor=focal_factor, camera=camera, settings=settings,
                         landmarker=EnsembleLandmarker(models, max_width=max_width))

    def estimate(self, frame: ImageFrame) -> RotationFrame:
        return RotationFrame.missing(self.info, frame.t, OFFLINE_ONLY, index=frame.index)

    def __enter__(self) -> MediaPipeEnsembleFitEstimator:
        return self
