"""The two kinds of frame that travel through the producer side.

``ImageFrame``: a decoded camera/file/upload image on its way to an estimator.
``RotationFrame``: what an estimator (or a replay) produces per image: world rotations of named
segments, on their way into the ring buffer and then the extractor.

Conventions (as in ``core``, docs/conventions.md): rotations are active, act on column vectors
and map segment coordinates to world coordinates (``seg2world``); the world frame is the
estimator's own (for MediaPipe and most image models: the camera's axes, x right, y down,
z away from the camera). Times are float64 seconds: a monotonic clock read when a live frame was
read, or the media timestamp for a file (continued across loops). Image keypoints are pixels of
the unmirrored image the estimator saw, ``[K, 3]`` = (x, y, confidence 0..1).

``stream_info_of`` and ``recording_of`` map a stream's layout to a ``core.io.recording.Recording``
and back (replays, imports, offline processing and re-extraction of a stored session).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from core.io.recording import Recording

if TYPE_CHECKING:
    from core.tables import Table

__all__ = ["ImageFrame", "RotationFrame", "StreamInfo"]

Float = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class ImageFrame:
    """One decoded image: ``image`` uint8 ``[H, W, 3]`` in OpenCV's BGR order.

    ``t`` is the capture time in seconds (see module docstring); ``index`` counts frames read
    from the source since it was opened (0-based, continued across loops and reopenings).
    """

    image: NDArray[np.uint8]
    t: float
    index: int


@dataclass(frozen=True, slots=True)
class StreamInfo:
    """What stays constant over a stream of rotation frames: its layout and where it is from.

    ``segments`` names the rows of ``RotationFrame.R``; ``keypoint_names`` the rows of
    ``RotationFrame.keypoints`` (empty when the estimator gives none). ``skeleton`` and
    ``table`` name files under ``calibrations/`` (``core.tables.load_skeleton`` /
    ``load_table``). ``rest`` is the body model's rest pose ``[J, 3, 3]`` when its skeleton
    says ``rest_pose: from_stream``; ``up`` overrides the skeleton's world up axis.
    """

    estimator: str
    skeleton: str
    table: str
    segments: tuple[str, ...]
    keypoint_names: tuple[str, ...] = ()
    rest: Float | None = None
    up: tuple[float, float, float] | None = None
    image_size: tuple[int, int] | None = None  # (width, height) of the images, when known

    def __post_init__(self) -> None:
        if not self.segments:
            raise ValueError("StreamInfo.segments: expected at least one segment name")
        if len(set(self.segments)) != len(self.segments):
            raise ValueError(f"StreamInfo.segments: names must be unique, got {self.segments}")
        if self.rest is not None and np.shape(self.rest) != (len(self.segments), 3, 3):
            raise ValueError(f"StreamInfo.rest: expected shape ({len(self.segments)}, 3, 3), "
                             f"got {np.shape(self.rest)}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready plain types (``rest`` as nested lists: an exact float64 round trip)."""
        return {
            "estimator": self.estimator, "skeleton": self.skeleton, "table": self.table,
            "segments": list(self.segments), "keypoint_names": list(self.keypoint_names),
            "rest": None if self.rest is None else np.asarray(self.rest, np.float64).tolist(),
            "up": None if self.up is None else [float(x) for x in self.up],
            "image_size": None if self.image_size is None else [int(x) for x in self.image_size],
        }

    @classmethod
    def from_dict(cls, obj: dict[str, Any]) -> StreamInfo:
        """The inverse of ``to_dict``."""
        rest = None if obj["rest"] is None else np.array(obj["rest"], np.float64).reshape(-1, 3, 3)
        up, size = obj["up"], obj["image_size"]
        return cls(estimator=obj["estimator"], skeleton=obj["skeleton"], table=obj["table"],
                   segments=tuple(obj["segments"]), keypoint_names=tuple(obj["keypoint_names"]),
                   rest=rest, up=None if up is None else (up[0], up[1], up[2]),
                   image_size=None if size is None else (size[0], size[1]))


@dataclass(frozen=True, slots=True)
class RotationFrame:
    """One estimate: the pose of one person at capture time ``t``.

    Shapes, with J = ``len(info.segments)`` and K = ``len(info.keypoint_names)``:
    ``R`` float64 ``[J, 3, 3]`` (seg2world; NaN when ``valid`` is False), ``root`` float64
    ``[3]`` metres in the world frame or None when the estimator has no translation,
    ``keypoints`` float64 ``[K, 3]`` or None, ``confidence`` float64 ``[J]`` in 0..1.
    ``valid`` is False when no person was found or the output was unusable; ``reason`` says why.
    ``index`` is the source frame number it came from (-1 when unknown).
    """

    info: StreamInfo
    t: float
    R: Float
    root: Float | None = None
    keypoints: Float | None = None
    confidence: Float | None = None
    valid: bool = True
    reason: str = ""
    index: int = -1
    extra: dict[str, float] = field(default_factory=dict)

    @classmethod
    def missing(cls, info: StreamInfo, t: float, reason: str, *, index: int = -1) -> RotationFrame:
        """A frame with no usable pose (NaN rotations), e.g. no person in the image."""
        J = len(info.segments)
        return cls(info=info, t=t, R=np.full((J, 3, 3), np.nan), confidence=np.zeros(J),
                   valid=False, reason=reason, index=index)


def stream_info_of(rec: Recording, *, estimator: str, table: Table, keypoints: bool = True) -> StreamInfo:
    """The stream layout of ``rec`` read with ``table`` (its body model is the skeleton);
    ``keypoints`` False leaves out the keypoint names (a stream that carries no keypoints)."""
    up = None if rec.up is None else (float(rec.up[0]), float(rec.up[1]), float(rec.up[2]))
    return StreamInfo(estimator=estimator, skeleton=table.body_model, table=table.id, segments=rec.segments,
                      keypoint_names=rec.kp_names if keypoints else (), rest=rec.rest, up=up)


def recording_of(info: StreamInfo, *, R: Float, t: Float, root: Float | None = None,
                 keypoints: Float | None = None, confidence: Float | None = None,
                 source: str = "") -> Recording:
    """A ``Recording`` of frames in ``info``'s layout (segments, rest pose, up axis, table; the
    keypoint names only with ``keypoints``), float64 as ``core`` expects."""
    return Recording(
        R=R, t=t, segments=info.segments, root=root,
        rest=None if info.rest is None else np.asarray(info.rest, np.float64),
        up=None if info.up is None else np.asarray(info.up, np.float64),
        table=info.table or None, source=source, keypoints=keypoints,
        kp_names=info.keypoint_names if keypoints is not None else (), confidence=confidence)
