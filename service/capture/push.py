"""Frames pushed from elsewhere (a browser webcam sending JPEGs) into the capture worker.

``PushChannel`` is made in the web-service process and handed to the worker process when it is
started (a ``multiprocessing`` spawn ``Process`` argument; like any multiprocessing queue it
cannot be sent later through another queue). The service calls ``push(jpeg, t)``; the worker
wraps the channel in a ``PushSource``, a ``FrameSource`` like a camera.

- ``push`` checks cheaply (type, size limit, JPEG start ``FFD8FF`` and end ``FFD9`` markers, the
  frame header's (SOFn) width x height at most ``max_pixels``, finite ``t``) and raises
  ``ValueError`` with the reason; it does not wait for the worker: when
  the queue is full (``maxsize``, 2 by default) the oldest queued frame is discarded (at most a
  50 ms wait, for a frame still being flushed into the pipe) and counted in ``dropped``, so a
  worker that falls behind gets the newest frames.
- ``t`` is the frame's capture time in seconds on ``time.monotonic()``'s clock. On Linux that
  clock (CLOCK_MONOTONIC) is system-wide, so a time read in the service process is comparable
  with the worker's; the service converts a browser timestamp to it (or uses the arrival time).
- ``PushSource`` checks the header again (a JPEG bomb, a few KB declaring 8192 x 8192, would cost
  200 MB decoded) and decodes with ``cv2.imdecode`` into BGR uint8; a payload that does not decode,
  or whose ``t`` is not after the previous frame's, is rejected (``health().rejected``,
  ``last_error``) and the stream goes on. Its state is OPENING until the first frame, then LIVE;
  a stalled sender shows as a growing ``since_last_frame`` (there is no reconnecting to do).
"""

from __future__ import annotations

import math
import multiprocessing
import queue
import threading
import time
from multiprocessing.context import BaseContext
from types import TracebackType
from typing import Any, Self

import cv2
import numpy as np

from service.capture.sources import SourceHealth, SourceState, as_bgr
from service.frames import ImageFrame

__all__ = ["DEFAULT_MAX_BYTES", "MAX_PIXELS", "PushChannel", "PushSource", "check_jpeg", "jpeg_size"]

#: Largest JPEG ``push`` accepts by default (a 1080p webcam frame is well under 1 MiB).
DEFAULT_MAX_BYTES = 4 * 1024 * 1024
#: Most pixels a JPEG may declare (width x height, read from its header before decoding):
#: 1920 x 1080 in either orientation. Decoded, that is 6 MiB of BGR.
MAX_PIXELS = 1920 * 1080
_SOI = b"\xff\xd8\xff"  # start of image + the first marker's FF
_EOI = b"\xff\xd9"
_EOI_WINDOW = 64  # bytes at the end searched for EOI (some encoders pad after it)
_DISCARD_WAIT = 0.05  # seconds push may wait to take the oldest frame out of a full queue


# SOFn markers (frame headers: C4 is DHT, C8 JPG, CC DAC); standalone markers carry no length
_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
_STANDALONE = frozenset((0x01, *range(0xD0, 0xD8)))


def jpeg_size(data: bytes | bytearray | memoryview) -> tuple[int, int] | str:
    """``(width, height)`` from a JPEG's frame header (SOFn), walking the marker segments from
    its start without decoding anything; else a reason (no header before the image data)."""
    view = memoryview(data)
    n, i = len(view), 2
    while i + 4 <= n:
        if view[i] != 0xFF:
            return f"not a JPEG: byte {i} is {view[i]:02x}, expected a marker (ff)"
        marker = view[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in _STANDALONE:
            i += 2
            continue
        length = (view[i + 2] << 8) | view[i + 3]
        if marker in _SOF:
            if length < 8 or i + 9 > n:
                return "truncated JPEG frame header (SOF)"
            height = (view[i + 5] << 8) | view[i + 6]
            width = (view[i + 7] << 8) | view[i + 8]
            if not width or not height:
                return f"JPEG declares {width}x{height} (a height set later, by DNL, is not supported)"
            return width, height
        if marker in (0xDA, 0xD9):  # start of scan / end of image before any frame header
            break
        if length < 2:
            return f"corrupt JPEG: segment {marker:02x} of length {length} at byte {i}"
        i += 2 + length
    return "not a JPEG: no frame header (SOFn) before the image data"


def check_jpeg(data: object, max_bytes: int = DEFAULT_MAX_BYTES, max_pixels: int = MAX_PIXELS) -> str:
    """Why ``data`` cannot be a JPEG frame ("" when it passes the cheap checks: size, markers and
    the header's width x height, at most ``max_pixels``, read without decoding)."""
    if not isinstance(data, bytes | bytearray | memoryview):
        return f"expected bytes, got {type(data).__name__}"
    n = len(data)
    if n < 8:
        return f"{n} bytes is too short for a JPEG"
    if n > max_bytes:
        return f"{n} bytes exceeds the {max_bytes}-byte limit"
    view = memoryview(data)
    if bytes(view[:3]) != _SOI:
        return f"not a JPEG: starts with {bytes(view[:3]).hex()}, expected ffd8ff"
    if _EOI not in bytes(view[-_EOI_WINDOW:]):
        return "truncated JPEG: no end marker ffd9 at its end"
    size = jpeg_size(view)
    if isinstance(size, str):
        return size
    if size[0] * size[1] > max_pixels:
        return (f"{size[0]}x{size[1]} = {size[0] * size[1]} pixels exceeds the {max_pixels}-pixel limit "
                f"(1920x1080 is {1920 * 1080}); send the camera at a lower resolution")
    return ""


class PushChannel:
    """A bounded cross-process queue of ``(jpeg, t)`` frames; a full queue drops its oldest frame.

    Create it in the service process; pass it to the worker as a spawn ``Process`` argument.
    ``context`` is the multiprocessing context the worker is started with (spawn by default).
    ``close()`` it in the service process at shutdown (queued frames may then be lost).
    """

    def __init__(self, *, maxsize: int = 2, max_bytes: int = DEFAULT_MAX_BYTES, max_pixels: int = MAX_PIXELS,
                 context: BaseContext | None = None) -> None:
        if maxsize < 1 or max_bytes < 8 or max_pixels < 1:
            raise ValueError(f"PushChannel: expected maxsize >= 1, max_bytes >= 8 and max_pixels >= 1, got "
                             f"{maxsize}, {max_bytes}, {max_pixels}")
        ctx: Any = context or multiprocessing.get_context("spawn")
        self.max_bytes = max_bytes
        self.max_pixels = max_pixels
        self._queue: Any = ctx.Queue(maxsize)
        self._counts: Any = ctx.Array("q", 3)  # pushed, dropped, refused (shared by both processes)

    def push(self, jpeg: bytes, t: float) -> None:
        """Queue one JPEG captured at ``t`` (monotonic seconds); ValueError says why it is refused."""
        reason = check_jpeg(jpeg, self.max_bytes, self.max_pixels)
        if not reason and not (isinstance(t, int | float) and math.isfinite(t)):
            reason = f"t must be finite seconds, got {t!r}"
        if reason:
            self._count(2)
            raise ValueError(f"push: {reason}")
        item = (bytes(jpeg), float(t))
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            try:  # discard the oldest; the short wait covers a frame still in our feeder thread
                self._queue.get(timeout=_DISCARD_WAIT)
            except queue.Empty:  # the worker took it meanwhile
                pass
            else:
                self._count(1)
            try:
                self._queue.put_nowait(item)
            except queue.Full:
                self._count(1)  # still full: this frame is the one dropped
                return
        self._count(0)

    @property
    def pushed(self) -> int:
        """Frames accepted into the queue (some of them may later be dropped)."""
        return self._read(0)

    @property
    def dropped(self) -> int:
        """Frames discarded because the queue was full."""
        return self._read(1)

    @property
    def refused(self) -> int:
        """``push`` calls refused by the checks."""
        return self._read(2)

    def get(self, timeout: float) -> tuple[bytes, float] | None:
        """The oldest queued ``(jpeg, t)``, waiting up to ``timeout`` s (worker side)."""
        try:
            item: tuple[bytes, float] = self._queue.get(timeout=max(0.0, timeout))
        except queue.Empty:
            return None
        return item

    def close(self) -> None:
        """Close this process's end without waiting for queued frames to be flushed."""
        self._queue.close()
        self._queue.cancel_join_thread()

    def _read(self, i: int) -> int:
        """A count, read without the array's lock: a worker killed while holding that lock
        must not hang whoever reads the counts next (an aligned int64 read is atomic)."""
        return int(self._counts.get_obj()[i])

    def _count(self, i: int) -> None:
        with self._counts.get_lock():
            self._counts[i] += 1


class PushSource:
    """The worker-side ``FrameSource`` of a ``PushChannel``: decoded BGR frames with the pusher's t.

    ``index`` counts decoded frames (0-based). ``close()`` stops this reader only; the channel
    belongs to the process that made it.
    """

    live = True

    def __init__(self, channel: PushChannel, *, name: str = "push") -> None:
        self._channel = channel
        self._name = name
        self._lock = threading.Lock()
        self._closed = threading.Event()
        self._state = SourceState.OPENING
        self._error = ""
        self._index = 0
        self._rejected = 0
        self._last_t: float | None = None
        self._last_frame_at: float | None = None
        self._size: tuple[int, int] | None = None

    @property
    def name(self) -> str:
        return self._name

    def __repr__(self) -> str:
        return f"PushSource({self._name!r}, state={self._state.value})"

    def read(self, timeout: float | None = None) -> ImageFrame | None:
        """The next decodable frame, or None when none came within ``timeout`` s (None: wait)."""
        deadline = None if timeout is None else time.monotonic() + max(0.0, timeout)
        while not self._closed.is_set():
            wait = 0.1 if deadline is None else min(0.1, deadline - time.monotonic())
            item = self._channel.get(wait)
            if item is not None:
                frame = self._decode(*item)
                if frame is not None:
                    return frame
            if deadline is not None and time.monotonic() >= deadline:
                return None
        return None

    def health(self) -> SourceHealth:
        with self._lock:
            since = None if self._last_frame_at is None else time.monotonic() - self._last_frame_at
            return SourceHealth(state=self._state, last_error=self._error, since_last_frame=since,
                                frames_read=self._index, frame_size=self._size,
                                rejected=self._rejected + self._channel.refused,
                                dropped=self._channel.dropped)

    def close(self) -> None:
        self._closed.set()
        with self._lock:
            self._state = SourceState.CLOSED

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def _decode(self, jpeg: bytes, t: float) -> ImageFrame | None:
        refused = check_jpeg(jpeg, self._channel.max_bytes, self._channel.max_pixels)  # never decode a bomb
        raw = None if refused else cv2.imdecode(np.frombuffer(jpeg, dtype=np.uint8), cv2.IMREAD_COLOR)
        image = as_bgr(None if raw is None else np.asarray(raw))
        with self._lock:
            if refused:
                reason = refused
            elif image is None:
                reason = f"{len(jpeg)} bytes do not decode as a JPEG image"
            elif self._last_t is not None and not t > self._last_t:
                reason = f"t={t:.6f} is not after the previous frame's t={self._last_t:.6f}"
            else:
                frame = ImageFrame(image=image, t=t, index=self._index)
                self._index += 1
                self._last_t = t
                self._last_frame_at = time.monotonic()
                self._size = (int(image.shape[1]), int(image.shape[0]))
                if self._state is SourceState.OPENING:
                    self._state = SourceState.LIVE
                return frame
            self._rejected += 1
            self._error = f"frame rejected: {reason}"
            return None
