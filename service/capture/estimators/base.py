"""The estimator protocol: one image in, one ``RotationFrame`` out.

An estimator is built once (loading its model may take seconds and may fail with a clear
``EstimatorError``), then called once per image from a single thread. ``estimate`` never raises
for a bad or empty image: it returns ``RotationFrame.missing(...)`` with a reason. ``close``
releases the model.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from service.frames import ImageFrame, RotationFrame, StreamInfo

__all__ = ["Estimator", "EstimatorError"]


class EstimatorError(RuntimeError):
    """An estimator cannot be built or used: missing model, bad manifest, wrong output shape."""


@runtime_checkable
class Estimator(Protocol):
    """What the worker needs from any body-model estimator."""

    @property
    def info(self) -> StreamInfo:
        """The stream layout this estimator produces (constant for its lifetime)."""
        ...

    def estimate(self, frame: ImageFrame) -> RotationFrame:
        """Estimate the pose in ``frame.image`` (BGR uint8); ``t``/``index`` are copied through."""
        ...

    def close(self) -> None:
        """Release the model; the estimator must not be used afterwards."""
        ...
