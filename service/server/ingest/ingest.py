"""Frames from elsewhere: ``WS /ws/ingest`` (rotations or landmarks) and the shared plumbing of
``WS /ws/camera`` (``service.server.ingest.camera``). docs/protocol.md ("Ingest", "Browser camera") is the
reference for clients.

- An ingest connection opens with a JSON ``hello`` that declares its layout (``parse_hello``,
  validated completely: table, skeleton, segments, rest pose, up axis), is answered with
  ``ready`` (or an ``error`` and a close with 1008), and becomes a live stream
  (``LiveStream(reader=None)`` in ``runtime.streams``) that viewers watch on
  ``/ws/streams/{id}``. It is removed, and its viewers sent an ``end``, when the connection closes.
- Then one msgpack frame per message. ``RotationDecoder`` / ``LandmarkDecoder`` check each one
  (sans I/O) and raise ``FrameError`` with the reason; a bad frame is answered with
  ``{"type": "error", "seq": n, "reason": ...}`` and counted, and the connection stays up. A
  message over the size limit closes the connection with 1009.
- Kind ``landmarks`` (a browser running MediaPipe itself) goes through the server's landmark
  rig, as the server's own camera does, and the angle frames come back on the same socket (it is
  a subscriber of its own stream). Both kinds get an ``ack`` with counters at most once per
  ``ack_interval_s`` when something changed.
- Everything a connection sends goes through one queue and one sender task (latest wins, the
  broadcaster's rules), so a client that does not read never blocks the server.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
import logging
import math
import re
import time
from collections import deque
from collections.abc import Awaitable, Callable, Coroutine
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import msgpack
import numpy as np
from fastapi import FastAPI, WebSocket
from numpy.typing import NDArray

from core.extractor import AngleExtractor
from core.filters import FilterSpec
from core.rig.landmark_rig import LANDMARKS, SEGMENTS, rig_confidence, rig_rotations
from core.rotations import inspect_rotations, orthonormalize
from core.tables import SchemaError, Table, load_table, shipped_skeletons, shipped_tables
from service.frames import RotationFrame, StreamInfo
from service.server.access import Access, websocket_access
from service.server.broadcast import CLOSE_TRY_AGAIN, Broadcaster, Subscriber
from service.server.live import LiveStream, StreamExtractor
from service.server.protocol import PROTOCOL_VERSION, hello_message

if TYPE_CHECKING:
    from service.server.runtime import Runtime

__all__ = [
    "CLOSE_POLICY",
    "CLOSE_TOO_BIG",
    "FrameError",
    "HelloError",
    "IngestConfig",
    "IngestHub",
    "IngestSetup",
    "LandmarkDecoder",
    "RotationDecoder",
    "add_ingest_routes",
    "parse_camera_hello",
    "parse_hello",
]

log = logging.getLogger("jointangles.ingest")

CLOSE_POLICY = 1008  # a refused hello or access
CLOSE_TOO_BIG = 1009  # a message over the size limit
CLOSE_SERVER_ERROR = 1011
Float = NDArray[np.float64]
Kind = Literal["rotations", "landmarks"]
#: The rig's stream layout: what a ``landmarks`` connection (and the browser camera) produces.
RIG_SKELETON, RIG_TABLE = "MediaPipeRig", "mediapipe_landmarks"
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
_SEGMENT = re.compile(r"[^\x00-\x1f]{1,64}")
_MAX_REASON = 200  # characters of a client's own "reason" kept
_LANDMARK_RANGE_M = 10.0  # |world landmark| beyond this is not MediaPipe world metres


@dataclass(frozen=True, slots=True)
class IngestConfig:
    """Limits of the ingest and camera endpoints (the service's settings may fill them).

    ``max_message_bytes`` applies to every ingest message, hello included; ``max_camera_bytes``
    to every camera message. uvicorn's own ``ws_max_size`` must be at least the larger of the
    two (``ws_max_size`` below): uvicorn closes a bigger message itself, with 1009, before the
    application sees it.
    """

    max_message_bytes: int = 64 * 1024
    max_camera_bytes: int = 1024 * 1024
    max_ingest_streams: int = 64
    max_segments: int = 256
    ack_interval_s: float = 1.0
    hello_timeout_s: float = 10.0

    def __post_init__(self) -> None:
        if self.max_message_bytes < 1024 or self.max_camera_bytes < 1024:
            raise ValueError("IngestConfig: message limits must be at least 1024 bytes")
        if self.max_ingest_streams < 0 or self.max_segments < 1:
            raise ValueError("IngestConfig: max_ingest_streams >= 0 and max_segments >= 1 expected")
        if not (self.ack_interval_s > 0 and self.hello_timeout_s > 0):
            raise ValueError("IngestConfig: ack_interval_s and hello_timeout_s must be > 0")

    @property
    def ws_max_size(self) -> int:
        """The smallest uvicorn ``ws_max_size`` that leaves these limits to the application."""
        return max(self.max_message_bytes, self.max_camera_bytes)


class HelloError(ValueError):
    """A hello (or the admission of a connection) is refused; ``code`` is the close code."""

    def __init__(self, reason: str, code: int = CLOSE_POLICY) -> None:
        super().__init__(reason)
        self.code = code


class FrameError(ValueError):
    """One frame is refused; the message is the reason sent back to the client."""


# -- the hello -------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class IngestSetup:
    """What a valid hello declared: the stream's layout and its table."""

    kind: Kind
    name: str | None
    info: StreamInfo
    table: Table


_HELLO_KEYS: dict[str, frozenset[str]] = {
    "rotations": frozenset({"type", "protocol", "kind", "stream", "estimator", "skeleton", "segments",
                            "rest", "up", "table"}),
    "landmarks": frozenset({"type", "protocol", "kind", "stream", "estimator", "skeleton", "table",
                            "image_size"}),
}


def parse_hello(text: str, *, max_segments: int = 256) -> IngestSetup:
    """Validate an ingest hello completely (see module docstring); ``HelloError`` says why not."""
    try:
        doc = json.loads(text)
    except ValueError as exc:
        raise HelloError(f"hello: not JSON ({exc})") from None
    if not isinstance(doc, dict):
        raise HelloError(f"hello: expected a JSON object, got {type(doc).__name__}")
    if doc.get("type") != "hello":
        raise HelloError(f"hello: expected type 'hello' first, got {doc.get('type')!r}")
    if doc.get("protocol") != PROTOCOL_VERSION:
        raise HelloError(f"protocol: this server speaks {PROTOCOL_VERSION}, got {doc.get('protocol')!r}")
    kind = doc.get("kind")
    if kind not in _HELLO_KEYS:
        raise HelloError(f"kind: expected 'rotations' or 'landmarks', got {kind!r}")
    unknown = sorted(set(doc) - _HELLO_KEYS[kind])
    if unknown:
        raise HelloError(f"hello: unknown field(s) {unknown} for kind {kind!r}; expected some of "
                         f"{sorted(_HELLO_KEYS[kind])}")
    name = _stream_name(doc.get("stream"))
    estimator = doc.get("estimator", "ingest" if kind == "rotations" else "browser-mediapipe")
    if not (isinstance(estimator, str) and _NAME.fullmatch(estimator)):
        raise HelloError(f"estimator: expected a short name (letters, digits, '_', '.', '-'), got "
                         f"{estimator!r}")
    table = _hello_table(doc.get("table") or (RIG_TABLE if kind == "landmarks" else None))
    body_model = _hello_skeleton(doc.get("skeleton"), table)
    if kind == "landmarks":
        if body_model != RIG_SKELETON:
            raise HelloError(f"table: {table.id!r} is for body model {body_model}; landmark frames go "
                             f"through the landmark rig ({RIG_SKELETON}), e.g. table {RIG_TABLE!r}")
        size = _image_size(doc.get("image_size"))
        info = StreamInfo(estimator=estimator, skeleton=body_model, table=table.id, segments=SEGMENTS,
                          keypoint_names=LANDMARKS, image_size=size)
        _check_layout(table, info)
        return IngestSetup(kind="landmarks", name=name, info=info, table=table)
    segments = _segments(doc.get("segments"), max_segments)
    rest = _rest(doc.get("rest"), len(segments))
    up = _up(doc.get("up"))
    info = StreamInfo(estimator=estimator, skeleton=body_model, table=table.id, segments=segments,
                      rest=rest, up=up)
    _check_layout(table, info)
    return IngestSetup(kind="rotations", name=name, info=info, table=table)


def parse_camera_hello(text: str) -> tuple[str | None, Table]:
    """A browser camera's hello: ``{"type": "hello", "protocol": 1, "stream"?, "table"?}`` ->
    (stream name or None, the table: a landmark-rig table, default mediapipe_landmarks)."""
    try:
        doc = json.loads(text)
    except ValueError as exc:
        raise HelloError(f"hello: not JSON ({exc})") from None
    if not isinstance(doc, dict) or doc.get("type") != "hello":
        raise HelloError("hello: expected a JSON object with type 'hello' first")
    if doc.get("protocol") != PROTOCOL_VERSION:
        raise HelloError(f"protocol: this server speaks {PROTOCOL_VERSION}, got {doc.get('protocol')!r}")
    unknown = sorted(set(doc) - {"type", "protocol", "stream", "table"})
    if unknown:
        raise HelloError(f"hello: unknown field(s) {unknown}; expected some of ['protocol', 'stream', "
                         f"'table', 'type']")
    name = _stream_name(doc.get("stream"))
    table = _hello_table(doc.get("table") or RIG_TABLE)
    if table.body_model != RIG_SKELETON:
        raise HelloError(f"table: {table.id!r} is for body model {table.body_model}; the camera's estimator "
                         f"gives landmark-rig segments ({RIG_SKELETON}), e.g. table {RIG_TABLE!r}")
    _check_layout(table, StreamInfo(estimator="camera", skeleton=RIG_SKELETON, table=table.id,
                                    segments=SEGMENTS))
    return name, table


def _stream_name(name: object) -> str | None:
    if name is None or (isinstance(name, str) and _NAME.fullmatch(name)):
        return name
    raise HelloError(f"stream: expected 1-64 letters, digits, '_', '.', '-' (starting with a letter or "
                     f"digit), got {name!r}")


def _hello_table(value: object) -> Table:
    if value is None:
        raise HelloError(f"table: required for kind 'rotations' (one of {sorted(shipped_tables())})")
    if not isinstance(value, str) or value not in shipped_tables():  # ids only, never a path
        raise HelloError(f"table: no table {value!r}; this server has {sorted(shipped_tables())}")
    try:
        return load_table(value)
    except (SchemaError, ValueError, OSError) as exc:  # pragma: no cover - a broken installation
        raise HelloError(f"table: {value!r} cannot be loaded ({exc})") from None


def _hello_skeleton(value: object, table: Table) -> str:
    """The table's body model; a named skeleton (file id or body model) must be the same one."""
    body_model = table.body_model
    if value is None:
        return body_model
    files = {path.stem: model for model, path in shipped_skeletons().items()}
    model = files.get(value) if isinstance(value, str) else None
    model = model or (value if isinstance(value, str) and value in shipped_skeletons() else None)
    if model is None:
        raise HelloError(f"skeleton: unknown {value!r}; known are {sorted(files)} (or their body models "
                         f"{sorted(files.values())})")
    if model != body_model:
        raise HelloError(f"skeleton: {value!r} ({model}) does not match table {table.id!r}, which is for "
                         f"body model {body_model}")
    return body_model


def _segments(value: object, max_segments: int) -> tuple[str, ...]:
    if not isinstance(value, list) or not value:
        raise HelloError("segments: expected a non-empty list of segment names (the rows of R)")
    if len(value) > max_segments:
        raise HelloError(f"segments: {len(value)} names exceed the limit of {max_segments}")
    bad = [v for v in value if not (isinstance(v, str) and _SEGMENT.fullmatch(v))]
    if bad:
        raise HelloError(f"segments: expected names of 1-64 printable characters, got {bad[:3]!r}")
    dup = sorted({v for v in value if value.count(v) > 1})
    if dup:
        raise HelloError(f"segments: names must be unique, {dup} repeat")
    return tuple(value)


def _rest(value: object, n: int) -> Float | None:
    if value is None:
        return None
    try:
        rest = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise HelloError(f"rest: expected [{n}][3][3] numbers (one rotation per segment) or null") from None
    if rest.shape != (n, 3, 3):
        raise HelloError(f"rest: expected shape [{n}, 3, 3] (one rotation per segment), got "
                         f"{list(rest.shape)}")
    return rest


def _up(value: object) -> tuple[float, float, float] | None:
    if value is None:
        return None
    if not (isinstance(value, list) and len(value) == 3 and all(_is_number(v) for v in value)):
        raise HelloError(f"up: expected [x, y, z] (a unit vector) or null, got {value!r}")
    return (float(value[0]), float(value[1]), float(value[2]))


def _image_size(value: object) -> tuple[int, int] | None:
    if value is None:
        return None
    if not (isinstance(value, list) and len(value) == 2
            and all(isinstance(v, int) and not isinstance(v, bool) and 0 < v <= 16384 for v in value)):
        raise HelloError(f"image_size: expected [width, height] in pixels or null, got {value!r}")
    return (value[0], value[1])


def _check_layout(table: Table, info: StreamInfo) -> None:
    """The extractor's own construction checks: segments cover the table, rest pose, up axis."""
    try:
        AngleExtractor(table, segments=info.segments, rest=info.rest, up=info.up,
                       filter=FilterSpec(kind="none"))
    except ValueError as exc:
        reason = str(exc)
        strangers = sorted(set(info.segments) - set(table.skeleton.segment_names))
        if reason.startswith("stream lacks") and strangers:
            reason += f" (not names of {table.body_model}'s skeleton: {strangers[:8]})"
        raise HelloError(reason) from None


def _is_number(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


# -- frames ----------------------------------------------------------------------------------
def unpack_map(message: bytes | str, required: tuple[str, ...]) -> dict[str, Any]:
    """One msgpack message as a map with string keys holding ``required``; ``FrameError`` if not."""
    if isinstance(message, str):
        raise FrameError("frame: expected a binary msgpack message, got a text message")
    try:
        doc = msgpack.unpackb(message, raw=False)
    except Exception as exc:  # any decoding failure is the client's, never ours
        raise FrameError(f"frame: not msgpack ({type(exc).__name__}: {exc})"[:_MAX_REASON]) from None
    if not isinstance(doc, dict):
        raise FrameError(f"frame: expected a msgpack map, got {type(doc).__name__}")
    missing = [k for k in required if k not in doc]
    if missing:
        raise FrameError(f"frame: missing key(s) {missing}; a frame has {list(required)}")
    return doc


def read_time(value: object, last: float) -> float:
    """``t`` as float64 seconds, finite and after ``last``."""
    if not _is_number(value):
        raise FrameError(f"t: expected seconds as a number, got {type(value).__name__}")
    t = float(value)  # type: ignore[arg-type]
    if not math.isfinite(t):
        raise FrameError(f"t: expected a finite time, got {t}")
    if not t > last:
        raise FrameError(f"t: {t:.6f} s is not after the previous frame ({last:.6f} s)")
    return t


def read_floats(value: object, n: int, name: str, shape: str) -> Float:
    """A ``bin`` of ``n`` little-endian float32, finite, as float64."""
    if not isinstance(value, bytes):
        raise FrameError(f"{name}: expected bin of {n} little-endian float32 ({shape}), got "
                         f"{type(value).__name__}")
    if len(value) != 4 * n:
        raise FrameError(f"{name}: expected {4 * n} bytes ({shape} float32), got {len(value)}")
    arr = np.frombuffer(value, dtype="<f4").astype(np.float64)
    if not np.isfinite(arr).all():
        raise FrameError(f"{name}: {int((~np.isfinite(arr)).sum())} non-finite value(s)")
    return arr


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
            return read_floats(value, 3, "root", "[3]")
        if isinstance(value, list) and len(value) == 3 and all(_is_number(v) for v in value):
            root = np.array(value, dtype=np.float64)
            if np.isfinite(root).all():
                return root
        raise FrameError(f"root: expected [x, y, z] finite metres, a bin of 3 float32, or null, got "
                         f"{str(value)[:40]}")


class LandmarkDecoder:
    """Validates ``landmarks`` frames and applies the landmark rig (as the server's camera does).

    ``{"t", "world": bin float32 [33*3] | null, "visibility": bin float32 [33], "image": bin
    float32 [33*3]}``; ``world`` null is a frame where the client found no person.
    """

    N = len(LANDMARKS)

    def __init__(self, info: StreamInfo) -> None:
        self.info = info
        self.last_t = -math.inf
        self.repaired = 0  # the rig's rotations are exact: nothing to repair
        w, h = info.image_size or (1, 1)  # no image size: keypoints stay normalised (a 1x1 image)
        self._scale = np.array([w, h, 1.0])

    def decode(self, message: bytes | str) -> RotationFrame:
        doc = unpack_map(message, ("t", "world"))
        t = read_time(doc["t"], self.last_t)
        if doc["world"] is None:
            self.last_t = t
            return RotationFrame.missing(self.info, t, _client_reason(doc.get("reason"), "no person found"))
        world = read_floats(doc["world"], 3 * self.N, "world", f"[{self.N}, 3]").reshape(self.N, 3)
        far = float(np.abs(world).max())
        if far > _LANDMARK_RANGE_M:
            raise FrameError(f"world: a landmark {far:.3g} from the hip centre; expected MediaPipe world "
                             f"landmarks in metres (not pixels)")
        vis = doc.get("visibility")
        confidence = None
        if vis is not None:
            confidence = rig_confidence(read_floats(vis, self.N, "visibility", f"[{self.N}]"))
        image = doc.get("image")
        keypoints = None
        if image is not None:
            normalised = read_floats(image, 3 * self.N, "image", f"[{self.N}, 3]").reshape(self.N, 3)
            keypoints = normalised * self._scale
        R = rig_rotations(world)
        bad = np.flatnonzero(~np.isfinite(R).all(axis=(1, 2)))
        if len(bad):
            names = [SEGMENTS[int(i)] for i in bad]
            raise FrameError(f"world: degenerate landmarks (coincident points) for segment(s) {names}")
        self.last_t = t
        return RotationFrame(info=self.info, t=t, R=R, root=None, keypoints=keypoints,
                             confidence=confidence)


# -- the connections -------------------------------------------------------------------------
Authorize = Callable[[WebSocket, str | None, str], Awaitable[Access | None]]


@dataclass(slots=True)
class Link:
    """One ingest or camera connection: who (``access``), which stream, its counters.

    ``session`` is the session an invite binds the connection to (``Access.session_id`` when the
    access check sets one): the hook for recording a patient's own stream.
    """

    kind: str
    stream_id: str
    access: Access
    session: str | None = None
    received: int = 0  # messages after the hello
    accepted: int = 0
    rejected: int = 0
    repaired: int = 0  # ingest: near-rotations re-orthonormalised
    dropped: int = 0  # camera: frames replaced while the estimator was busy
    processed: int = 0  # camera: frames estimated
    last_error: str = ""
    handle_s: deque[float] = field(default_factory=lambda: deque(maxlen=600))  # server time per frame
    estimate_s: deque[float] = field(default_factory=lambda: deque(maxlen=60))  # camera only

    def counters(self) -> dict[str, Any]:
        doc: dict[str, Any] = {"type": "ack", "frames": self.accepted, "rejected": self.rejected}
        if self.kind != "camera":
            doc["repaired"] = self.repaired
        else:
            doc |= {"processed": self.processed, "dropped": self.dropped,
                    "estimate_ms": None if not self.estimate_s else
                    round(float(np.median(np.asarray(self.estimate_s))) * 1e3, 2)}
        return doc


class IngestHub:
    """The endpoints' shared state (``app.state.ingest``): limits, links, the camera slots."""

    def __init__(self, runtime: Runtime, config: IngestConfig, authorize: Authorize) -> None:
        self.runtime = runtime
        self.config = config
        self.authorize = authorize
        self.links: dict[str, Link] = {}  # stream id -> connection
        self.camera_active = 0  # camera slots taken (held until the estimator is closed)
        self._ids = itertools.count(1)
        # hooks for the app: a patient's invite records its own session on the new stream
        self.on_register: Callable[[Link, LiveStream], None] | None = None
        self.on_unregister: Callable[[Link, LiveStream], None] | None = None

    @property
    def max_camera_streams(self) -> int:
        return self.runtime.settings.max_camera_streams

    def ingest_count(self) -> int:
        return sum(1 for link in self.links.values() if link.kind != "camera")

    def claim(self, name: str | None, prefix: str) -> str:
        """A free stream id: ``name`` when it is free (HelloError 1013 when not), else prefix-n."""
        streams = self.runtime.streams
        if name is not None:
            if name in streams or name == "live":
                raise HelloError(f"stream {name!r} is already live; try again later or choose another name",
                                 CLOSE_TRY_AGAIN)
            return name
        while True:
            sid = f"{prefix}-{next(self._ids)}"
            if sid not in streams:
                return sid

    def register(self, link: Link, stream: LiveStream) -> None:
        self.runtime.streams[link.stream_id] = stream
        self.links[link.stream_id] = link
        if self.on_register is not None:
            self.on_register(link, stream)

    def unregister(self, link: Link, stream: LiveStream) -> None:
        """Remove the stream (if it is still this one) and tell its viewers it ended."""
        if self.runtime.streams.get(link.stream_id) is stream:
            del self.runtime.streams[link.stream_id]
        if self.links.get(link.stream_id) is link:
            del self.links[link.stream_id]
        if self.on_unregister is not None:
            self.on_unregister(link, stream)
        reason = f"the {_endpoint(link)} connection closed"
        stream.broadcaster.announce(json.dumps({"type": "end", "stream": link.stream_id, "reason": reason}))
        stream.broadcaster.end(reason)


def _endpoint(link: Link) -> str:
    return "camera" if link.kind == "camera" else "ingest"


def link_for(kind: str, stream_id: str, access: Access) -> Link:
    """A connection's ``Link``, bound to the invite's session when its access carries one."""
    return Link(kind=kind, stream_id=stream_id, access=access, session=getattr(access, "session_id", None))


def error_message(seq: int | None, reason: str) -> str:
    return json.dumps({"type": "error", "seq": seq, "reason": reason})


def reject(link: Link, sub: Subscriber, seq: int, reason: str) -> None:
    """Count a refused frame and queue its ``error`` for the client."""
    link.rejected += 1
    link.last_error = reason
    sub.offer(error_message(seq, reason))


async def refuse(websocket: WebSocket, code: int, reason: str) -> None:
    """Send an ``error`` (seq null) and close with ``code`` (the reason cut to what fits)."""
    with contextlib.suppress(Exception):
        await websocket.send_text(error_message(None, reason))
        await websocket.close(code=code, reason=_close_reason(reason))


def _close_reason(reason: str) -> str:
    return reason.encode()[:123].decode(errors="ignore")  # a close frame carries <= 123 bytes


def stream_extractor(rt: Runtime, table: str | None = None) -> StreamExtractor:
    """The extractor of an ingest or camera stream: the service's filter, the stream's table."""
    return StreamExtractor(filter=rt.settings.filter_spec(), table=table)


def ready_message(setup_kind: str, stream: LiveStream, info: StreamInfo, table: Table,
                  limit: int, ack_interval_s: float) -> str:
    """``ready``: the stream id, its channels and table as a viewer's hello gives them, limits."""
    hello = json.loads(hello_message(stream_id=stream.id, info=info, table=table, channels=table.channels,
                                     filter=None, nominal_rate_hz=None))
    doc = {"type": "ready", "protocol": PROTOCOL_VERSION, "stream": stream.id, "kind": setup_kind,
           "channels": hello["channels"], "table": hello["table"], "estimator": info.estimator,
           "max_message_bytes": limit, "ack_interval_s": ack_interval_s}
    if "warning" in hello:
        doc["warning"] = hello["warning"]
    return json.dumps(doc)


Outcome = tuple[int, str] | None  # how the receive loop wants the connection closed (None: it closed)


async def receive_message(websocket: WebSocket, limit: int) -> bytes | str | tuple[int, str] | None:
    """The next message; None when the client closed; ``(1009, reason)`` when it is too big."""
    message = await websocket.receive()
    if message["type"] == "websocket.disconnect":
        return None
    data: bytes | None = message.get("bytes")
    text: str | None = message.get("text")
    payload: bytes | str = data if data is not None else (text or "")
    size = len(payload) if isinstance(payload, bytes) else len(payload.encode())
    if size > limit:
        return (CLOSE_TOO_BIG, f"message of {size} bytes exceeds the {limit}-byte limit")
    return payload


async def run_link(websocket: WebSocket, link: Link, sub: Subscriber, broadcaster: Broadcaster,
                   receive_loop: Callable[[], Coroutine[Any, Any, Outcome]], ack_interval_s: float,
                   background: tuple[Callable[[], Coroutine[Any, Any, None]], ...] = ()) -> None:
    """Run a connection: its receive loop, one sender for ``sub``, the acks and ``background``;
    close as the receive loop says (1013 when the client is too slow, 1011 when a task failed)."""

    async def send(message: bytes | str) -> None:
        if isinstance(message, bytes):
            await websocket.send_bytes(message)
        else:
            await websocket.send_text(message)

    async def acks() -> None:
        last: dict[str, Any] = {}
        while True:
            await asyncio.sleep(ack_interval_s)
            doc = link.counters()
            if doc != last and link.received:
                sub.offer(json.dumps(doc))
                last = doc

    sender = asyncio.create_task(broadcaster.send_loop(sub, send), name=f"send {link.stream_id}")
    acker = asyncio.create_task(acks(), name=f"ack {link.stream_id}")
    receiver = asyncio.create_task(receive_loop(), name=f"receive {link.stream_id}")
    extra = [asyncio.create_task(fn(), name=f"{link.kind} {link.stream_id}") for fn in background]
    close: tuple[int, str] | None = None
    try:
        done, _ = await asyncio.wait({sender, receiver, *extra}, return_when=asyncio.FIRST_COMPLETED)
        failed = [t for t in done if t is not sender and t.exception() is not None]
        if failed:
            log.error("%s %s: a task failed", link.kind, link.stream_id, exc_info=failed[0].exception())
            close = (CLOSE_SERVER_ERROR, "internal error")
        elif receiver in done:
            close = receiver.result()
        elif sub.closed_reason:
            close = (CLOSE_TRY_AGAIN, sub.closed_reason)
    finally:
        for task in (receiver, acker, sender, *extra):
            await Broadcaster.cancel(task)
    if close is not None:
        with contextlib.suppress(Exception):
            await websocket.close(code=close[0], reason=_close_reason(close[1]))


# -- /ws/ingest ------------------------------------------------------------------------------
async def receive_hello(websocket: WebSocket, cfg: IngestConfig, limit: int) -> str | None:
    """The hello's text (None: the client left); ``HelloError`` for a late, big or binary one."""
    try:
        message = await asyncio.wait_for(receive_message(websocket, limit), cfg.hello_timeout_s)
    except TimeoutError:
        raise HelloError(f"no hello within {cfg.hello_timeout_s:g} s") from None
    if message is None:
        return None
    if isinstance(message, tuple):
        raise HelloError(message[1], message[0])
    if isinstance(message, bytes):
        raise HelloError("hello: the first message must be the JSON hello, as a text message")
    return message


async def serve_ingest(hub: IngestHub, websocket: WebSocket, ticket: str | None) -> None:
    """``WS /ws/ingest`` (see module docstring and docs/protocol.md "Ingest")."""
    access = await hub.authorize(websocket, ticket, "ingest")
    if access is None:
        return
    cfg, rt = hub.config, hub.runtime
    await websocket.accept()
    try:
        if hub.ingest_count() >= cfg.max_ingest_streams:
            raise HelloError(f"ingest streams are at capacity ({cfg.max_ingest_streams}); try again later",
                             CLOSE_TRY_AGAIN)
        text = await receive_hello(websocket, cfg, cfg.max_message_bytes)
        if text is None:
            return
        setup = parse_hello(text, max_segments=cfg.max_segments)
        stream_id = hub.claim(setup.name, "ingest")
    except HelloError as exc:
        await refuse(websocket, exc.code, str(exc))
        return
    stream = LiveStream(stream_id, None, extractor=stream_extractor(rt))
    link = link_for(setup.kind, stream_id, access)
    decoder: RotationDecoder | LandmarkDecoder = (
        LandmarkDecoder(setup.info) if setup.kind == "landmarks" else RotationDecoder(setup.info))
    # landmark clients get their own angle frames back: they subscribe to their stream
    sub = stream.broadcaster.subscribe("msgpack") if setup.kind == "landmarks" else Subscriber("msgpack", 16)
    hub.register(link, stream)
    log.info("ingest %s (%s, table %s) opened by %s", stream_id, setup.kind, setup.table.id, access.actor)

    async def receive_loop() -> Outcome:
        while True:
            message = await receive_message(websocket, cfg.max_message_bytes)
            if message is None or isinstance(message, tuple):
                return message
            seq = link.received
            link.received += 1
            start = time.perf_counter()
            try:
                stream.process(decoder.decode(message))
            except FrameError as exc:
                reject(link, sub, seq, str(exc))
                continue
            except Exception:  # a bug, not the client's fault: say so, log it, keep the stream
                log.exception("ingest %s: frame %d could not be processed", stream_id, seq)
                reject(link, sub, seq, "server error while processing this frame")
                continue
            link.accepted += 1
            link.repaired = decoder.repaired
            link.handle_s.append(time.perf_counter() - start)
            # messages already buffered are received without suspending: let the senders (ours
            # and every other connection's) run between frames of a client that sends a backlog
            await asyncio.sleep(0)

    try:
        await websocket.send_text(ready_message(setup.kind, stream, setup.info, setup.table,
                                                cfg.max_message_bytes, cfg.ack_interval_s))
        await run_link(websocket, link, sub, stream.broadcaster, receive_loop, cfg.ack_interval_s)
    except Exception:  # the client went away mid-send, or a bug: log, never take the server down
        log.debug("ingest %s ended with an exception", stream_id, exc_info=True)
    finally:
        stream.broadcaster.unsubscribe(sub)
        hub.unregister(link, stream)
        log.info("ingest %s closed: %d frames, %d rejected", stream_id, link.accepted, link.rejected)


# -- wiring ----------------------------------------------------------------------------------
def add_ingest_routes(app: FastAPI, runtime: Runtime, *, config: IngestConfig | None = None,
                      authorize: Authorize | None = None,
                      camera_estimator: str | None = None) -> IngestHub:
    """Register ``WS /ws/ingest`` and ``WS /ws/camera`` on ``app``; the hub is ``app.state.ingest``.

    ``authorize(websocket, ticket, action)`` returns the caller's ``Access`` or closes the socket
    and returns None (default: ``service.server.access.websocket_access`` with actions "ingest" / "camera"; an
    invite-aware check can replace it). ``camera_estimator`` is the estimator spec each camera
    connection's worker process runs (default ``mediapipe``).
    """
    from service.server.ingest.camera import serve_camera

    if authorize is None:

        async def default_authorize(websocket: WebSocket, ticket: str | None, action: str) -> Access | None:
            return await websocket_access(runtime, websocket, ticket, action)

        authorize = default_authorize
    hub = IngestHub(runtime, config or IngestConfig(), authorize)
    app.state.ingest = hub

    @app.websocket("/ws/ingest")
    async def ws_ingest(websocket: WebSocket, ticket: str | None = None) -> None:
        await serve_ingest(hub, websocket, ticket)

    @app.websocket("/ws/camera")
    async def ws_camera(websocket: WebSocket, ticket: str | None = None) -> None:
        await serve_camera(hub, websocket, ticket, camera_estimator)

    return hub
