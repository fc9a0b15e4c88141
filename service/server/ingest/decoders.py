"""Sans-I/O checks of one ingest frame: ``RotationDecoder`` and ``LandmarkDecoder`` turn a msgpack
message into a ``RotationFrame`` or raise ``FrameError`` with the reason sent back to the client.
``LandmarkDecoder`` turns landmarks into rotations by the body-model fit (one ``BodyFitter`` per
connection, about 2 ms a frame, on the caller's thread) or the landmark rig.

Conventions: ``t`` is float64 seconds, finite, within ``MAX_TIME_S`` of zero and at least
``MIN_STEP_S`` (1 ms) after the previous accepted frame's, so that the stream's rate (at most
1 kHz) and every interval downstream are finite; arrays are ``bin`` of little-endian float32
(``read_floats``), returned as float64, finite and within the range the field documents;
``unpack_map``, ``read_time`` and ``read_floats`` are the pieces the camera's decoder uses too.

A decoder raises nothing but ``FrameError`` for any message: whatever msgpack raises (malformed,
truncated, nested too deeply, extension types) is the client's error, not a server fault.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np
from numpy.typing import NDArray

from core.bodyfit import BodyFitter, observation
from core.rig.landmark_rig import LANDMARKS, SEGMENTS, rig_confidence, rig_rotations
from core.rotations import inspect_rotations, orthonormalize
from service.frames import RotationFrame, StreamInfo

__all__ = ["MAX_TIME_S", "MIN_STEP_S", "FrameError", "LandmarkDecoder", "LandmarkInput", "RotationDecoder",
           "is_number",
           "read_floats", "read_time", "unpack_map"]

Float = NDArray[np.float64]
_MAX_REASON = 200  # characters of a client's own "reason" kept
_LANDMARK_RANGE_M = 10.0  # |world landmark| beyond this is not MediaPipe world metres
_ROOT_RANGE_M = 1e6  # |root| beyond this is not a position in metres
_IMAGE_RANGE = 1e3  # |normalised image landmark| beyond this is not on (or near) the image
#: The smallest step between frames' ``t`` (seconds): the highest rate a stream can declare is 1 kHz.
MIN_STEP_S = 1e-3
#: The largest ``|t|`` (seconds, about 31,700 years): steps of 1 ms stay representable.
MAX_TIME_S = 1e12


_MAX, _MIN = np.maximum.reduce, np.minimum.reduce
_F4, _F8 = np.dtype("<f4"), np.dtype(np.float64)  # made once: a dtype string is parsed on every call


class FrameError(ValueError):
    """One frame is refused; the message is the reason sent back to the client."""


def is_number(v: object) -> bool:
    """A JSON number (an int or float, not a bool)."""
    return isinstance(v, int | float) and not isinstance(v, bool)


def unpack_map(message: bytes | str, required: tuple[str, ...]) -> dict[str, Any]:
    """One msgpack message as a map with string keys holding ``required``; ``FrameError`` if not."""
    if isinstance(message, str):
        raise FrameError("frame: expected a binary msgpack message, got a text message")
    try:
        doc = msgpack.unpackb(message, raw=False)
    except RecursionError:
        raise FrameError("frame: not msgpack (nested too deeply)") from None
    except Exception as exc:  # any decoding failure is the client's, never ours
        raise FrameError(f"frame: not msgpack ({type(exc).__name__}: {exc})"[:_MAX_REASON]) from None
    if not isinstance(doc, dict):
        raise FrameError(f"frame: expected a msgpack map, got {type(doc).__name__}")
    for k in doc:  # a loop, not all(...) over a generator: once per frame of every stream
        if not isinstance(k, str):
            raise FrameError("frame: expected a msgpack map with string keys")
    for k in required:
        if k not in doc:
            missing = [k for k in required if k not in doc]
            raise FrameError(f"frame: missing key(s) {missing}; a frame has {list(required)}")
    return doc


def read_time(value: object, last: float) -> float:
    """``t`` as float64 seconds: finite, ``|t| <= MAX_TIME_S``, at least ``MIN_STEP_S`` after ``last``."""
    if not is_number(value):
        raise FrameError(f"t: expected seconds as a number, got {type(value).__name__}")
    try:
        t = float(value)  # type: ignore[arg-type]
    except OverflowError:
        t = math.inf
    if not math.isfinite(t):
        raise FrameError(f"t: expected a finite time, got {t}")
    if abs(t) > MAX_TIME_S:
        raise FrameError(f"t: {t:.6g} s is beyond the {MAX_TIME_S:g} s a capture time may be (seconds, "
                         f"not milliseconds)")
    if not t - last >= MIN_STEP_S * (1 - 1e-6):  # 1 ms to within rounding (t = k / 1000 passes)
        raise FrameError(f"t: {t!r} s is not after the previous frame ({last!r} s) by at least 1 ms; "
                         f"times must be finite and increase by at least {MIN_STEP_S:g} s")
    return t


def read_floats(value: object, n: int, name: str, shape: str, limit: float = math.inf) -> Float:
    """A ``bin`` of ``n`` little-endian float32, finite and ``|v| <= limit``, as float64."""
    return _floats(value, n, name, shape, limit)[0]


def _floats(value: object, n: int, name: str, shape: str, limit: float = math.inf) -> tuple[Float, float]:
    """``read_floats`` and the largest ``|v|`` (one pass: NaN and inf show in the maximum)."""
    if not isinstance(value, bytes):
        raise FrameError(f"{name}: expected bin of {n} little-endian float32 ({shape}), got "
                         f"{type(value).__name__}")
    if len(value) != 4 * n:
        raise FrameError(f"{name}: expected {4 * n} bytes ({shape} float32), got {len(value)}")
    arr = np.frombuffer(value, _F4).astype(_F8)
    largest = float(_MAX(np.abs(arr), initial=0.0))  # ``.max(initial=0.0)`` without its Python layer
    if not math.isfinite(largest):
        raise FrameError(f"{name}: {int((~np.isfinite(arr)).sum())} non-finite value(s)")
    if largest > limit:
        raise FrameError(f"{name}: a value of {largest:.3g}; expected at most {limit:g} in size")
    return arr, largest


def _visibility(value: object, n: int) -> Float:
    """``n`` visibilities: ``read_floats`` of ``value``, in 0..1. In the common case two reductions
    (a NaN or inf fails their test too); a value that fails is read again for its reason."""
    if isinstance(value, bytes) and len(value) == 4 * n:
        arr = np.frombuffer(value, _F4).astype(_F8)
        if _MIN(arr) >= 0.0 and _MAX(arr) <= 1.0:
            return arr
    arr = read_floats(value, n, "visibility", f"[{n}]")  # its reason (not bin, size, non-finite), or:
    raise FrameError("visibility: expected values in 0..1")


def _shown(value: object) -> str:
    """A client's value as a short string for a reason (never the whole message)."""
    try:
        text = repr(value)
    except RecursionError:  # pragma: no cover - msgpack nests at most 1024 deep
        text = f"<a {type(value).__name__} nested too deeply>"
    return text[:40]


def _client_reason(value: object, default: str) -> str:
    return value[:_MAX_REASON] if isinstance(value, str) and value else default


class RotationDecoder:
    """Validates ``rotations`` frames: ``{"t", "R": bin float32 [J*9], "root": [3] | bin | null}``.

    ``R`` null is a frame with no pose: it goes on as an invalid frame with the client's
    ``reason``. Near-rotations are re-orthonormalised as the core
    does (``repaired`` counts the frames).
    """

    def __init__(self, info: StreamInfo) -> None:
        self.info = info
        self.J = len(info.segments)
        self.last_t = -math.inf
        self.repaired = 0

    def decode(self, message: bytes | str) -> RotationFrame:
        doc = unpack_map(message, ("t", "R"))
        t = read_time(doc["t"], self.last_t)
        if doc["R"] is None:
            self.last_t = t
            return RotationFrame.missing(self.info, t, _client_reason(doc.get("reason"), "no pose (client)"))
        flat = read_floats(doc["R"], 9 * self.J, "R", f"[{self.J}, 3, 3]")
        R = flat.reshape(self.J, 3, 3)
        report = inspect_rotations(R)
        if report.bad.any():
            rows = [int(i) for i in np.flatnonzero(report.bad)]
            more = f" (and {len(rows) - 1} more)" if len(rows) > 1 else ""
            raise FrameError(f"R: segment {self.info.segments[rows[0]]!r} (row {rows[0]}): "
                             f"{report.reasons[0]}{more}")
        if report.near.any():
            R[report.near] = orthonormalize(R[report.near])
            self.repaired += 1
        root = self._root(doc.get("root"))
        self.last_t = t
        return RotationFrame(info=self.info, t=t, R=R, root=root)

    @staticmethod
    def _root(value: object) -> Float | None:
        if value is None:
            return None
        if isinstance(value, bytes):
            return read_floats(value, 3, "root", "[3]", _ROOT_RANGE_M)
        if isinstance(value, list) and len(value) == 3 and all(is_number(v) for v in value):
            with contextlib.suppress(OverflowError):
                root = np.array([float(v) for v in value], dtype=np.float64)
                if np.isfinite(root).all() and np.abs(root).max() <= _ROOT_RANGE_M:
                    return root
        raise FrameError(f"root: expected [x, y, z] finite metres (at most {_ROOT_RANGE_M:g}), a bin of 3 "
                         f"float32, or null, got {_shown(value)}")


@dataclass(frozen=True, slots=True)
class LandmarkInput:
    """A checked landmark frame, before the rig or the fit: ``world [33, 3]`` metres, ``visibility
    [33]`` in 0..1 or None, ``keypoints [33, 3]`` (x px, y px, visibility) or None, ``t`` seconds."""

    info: StreamInfo
    t: float
    world: Float
    visibility: Float | None
    keypoints: Float | None

    def frame(self, R: Float, confidence: Float | None = None) -> RotationFrame:
        """The rig's frame from its rotations ``R [12, 3, 3]`` (``rig_rotations(self.world)``) and
        ``confidence`` (``rig_confidence(self.visibility)``, computed here when not given)."""
        if confidence is None and self.visibility is not None:
            confidence = rig_confidence(self.visibility)
        return RotationFrame(info=self.info, t=self.t, R=R, root=None, keypoints=self.keypoints,
                             confidence=confidence)


class LandmarkDecoder:
    """Validates ``landmarks`` frames and turns them into segment rotations as the server's camera
    does: by the body-model fit (``fit=True``: ``core.bodyfit``, needs ``info.image_size``) or the
    landmark rig.

    ``{"t", "world": bin float32 [33*3] | null, "visibility": bin float32 [33], "image": bin
    float32 [33*3]}``; ``world`` null is a frame where the client found no person (the fit then
    starts afresh). The fit needs ``image`` (normalised x, y, visibility; pixels with the image
    size) with every ``world``, and a visibility: ``visibility``, else the image's third column. A
    frame the fit cannot use (not converged, body dimensions not yet known) goes on as a missing
    frame with the fit's reason (degenerate world landmarks too: the fit judges them, where the rig
    refuses them); only a frame that breaks the protocol is a ``FrameError``.
    """

    N = len(LANDMARKS)
    _SHAPE = f"[{N}, 3]"  # of world and image, for their reasons (made once)

    def __init__(self, info: StreamInfo, *, fit: bool = False) -> None:
        if fit and info.image_size is None:
            raise ValueError("LandmarkDecoder: the body-model fit needs the stream's image_size")
        self.info = info
        self.last_t = -math.inf
        self.repaired = 0  # the rig's and the fit's rotations are exact: nothing to repair
        w, h = info.image_size or (1, 1)  # no image size: keypoints stay normalised (a 1x1 image)
        self._scale = np.array([w, h, 1.0])
        self.fitter: BodyFitter | None = BodyFitter() if fit else None

    def decode(self, message: bytes | str) -> RotationFrame:
        """``check`` and then the rig or the fit: one frame's rotations (``FrameError`` if refused)."""
        checked = self.check(message)
        if isinstance(checked, RotationFrame):
            return checked
        if self.fitter is not None:
            return self.fit(checked)
        R = rig_rotations(checked.world)
        bad = np.flatnonzero(~np.isfinite(R).all(axis=(1, 2)))
        if len(bad):
            raise FrameError(degenerate_reason(bad))
        return checked.frame(R)

    def check(self, message: bytes | str) -> RotationFrame | LandmarkInput:
        """The protocol's checks of one message: a frame with no person (a missing
        ``RotationFrame``), or the landmarks for the rig (``rig_rotations``, ``LandmarkInput.frame``)
        or the fit (``fit``); ``FrameError`` if refused. The frame's ``t`` is taken (the next must
        be 1 ms later) even if the rig then finds the landmarks degenerate."""
        doc = unpack_map(message, ("t", "world"))
        t = read_time(doc["t"], self.last_t)
        if doc["world"] is None:
            self.last_t = t
            if self.fitter is not None:
                self.fitter.reset()
            return RotationFrame.missing(self.info, t, _client_reason(doc.get("reason"), "no person found"))
        flat, far = _floats(doc["world"], 3 * self.N, "world", self._SHAPE)
        world = flat.reshape(self.N, 3)
        if far > _LANDMARK_RANGE_M:
            raise FrameError(f"world: a landmark {far:.3g} from the hip centre; expected MediaPipe world "
                             f"landmarks in metres (not pixels)")
        vis = doc.get("visibility")
        visibility = None
        if vis is not None:
            visibility = _visibility(vis, self.N)
        image = doc.get("image")
        keypoints = None
        if image is not None:
            normalised = read_floats(image, 3 * self.N, "image", self._SHAPE,
                                     _IMAGE_RANGE).reshape(self.N, 3)
            keypoints = normalised * self._scale
        if self.fitter is not None:
            visibility = self._fit_visibility(visibility, keypoints)
        self.last_t = t
        return LandmarkInput(info=self.info, t=t, world=world, visibility=visibility, keypoints=keypoints)

    def _fit_visibility(self, visibility: Float | None, keypoints: Float | None) -> Float:
        """The fit's visibility: ``visibility``, else the image's third column (checked)."""
        if keypoints is None:
            raise FrameError(f"image: required with world in this stream: the body-model fit (the hello gave "
                             f"image_size) needs MediaPipe's image landmarks, a bin of {self.N} * 3 float32 "
                             f"(normalised x, y, visibility), in every frame with a person")
        if visibility is None:
            visibility = keypoints[:, 2]
            if not ((visibility >= 0.0) & (visibility <= 1.0)).all():
                raise FrameError("image: expected its third column (visibility, used as no visibility was "
                                 "sent) in 0..1")
        return visibility

    def fit(self, checked: LandmarkInput) -> RotationFrame:
        """The body-model fit's frame of a checked frame (about 2 ms; a missing frame with the
        fit's reason when it cannot use it)."""
        assert self.fitter is not None and self.info.image_size is not None
        assert checked.keypoints is not None and checked.visibility is not None
        t, keypoints, visibility = checked.t, checked.keypoints, checked.visibility
        obs = observation(keypoints[:, :2], checked.world, visibility, self.info.image_size)
        try:
            fit = self.fitter.fit(t, obs)
        except np.linalg.LinAlgError:  # a singular step: a failed fit, not a server fault
            self.fitter.reset()
            fit = BodyFitter.missing(t, "the fit failed (a singular step)")
        if not fit.valid:
            return RotationFrame.missing(self.info, t, fit.reason)
        return RotationFrame(info=self.info, t=t, R=fit.R, root=fit.root, keypoints=keypoints,
                             confidence=rig_confidence(visibility))


def degenerate_reason(segments: NDArray[np.intp]) -> str:
    """Why the rig refused landmarks that leave ``segments`` (row numbers) undefined."""
    names = [SEGMENTS[int(i)] for i in segments]
    return f"world: degenerate landmarks (coincident points) for segment(s) {names}"
