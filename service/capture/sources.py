"""Frame sources for the capture worker: a local camera, a video file and a network stream.

All three read through ``cv2.VideoCapture`` and share one contract (``FrameSource``):

- ``read(timeout)`` returns the next ``ImageFrame`` (BGR uint8 ``[H, W, 3]``) or ``None`` when
  none came in time, the source is reconnecting, has ended or is closed. It never raises: a
  source that fails or is unplugged is released and reopened with backoff (``Backoff``: 0.5 s
  doubling to 10 s, back to 0.5 s after the next frame), and the outage shows in ``health()``.
  Backoff waits respect ``timeout``; a call that is inside OpenCV (opening, or a blocked grab)
  cannot be interrupted and returns within the stream's open/read timeouts.
- Times (``ImageFrame.t``, float64 seconds): a live camera or stream (``live`` True) stamps a
  frame with ``time.monotonic()`` read when OpenCV has grabbed it (before decoding). A file
  stamps it with its media timestamp, ``CAP_PROP_POS_MSEC`` (index / fps where that is not
  increasing), continued across loops and reopenings: a new pass starts one frame interval
  after the last frame sent, so filters see the video's own rate, not the processing speed.
- ``ImageFrame.index`` counts frames handed out since the source was built (0-based),
  continued across loops and reopenings.

States (``SourceState``): OPENING (first open not yet done) -> LIVE (open, frames coming) ->
RECONNECTING (open failed or the source was lost; ``last_error`` says why) -> LIVE ... ;
a non-looping file that reaches its end is ENDED (not an error); ``close()`` -> CLOSED.
Sources are read from one thread; ``health()`` and ``close()`` may be called from any thread.

OpenCV's own log (``[ WARN:0@...] cap_v4l.cpp ... can't open camera by index``) is silenced
around every camera open (``quiet_opencv``): a missing camera is reported once, in our words,
by ``probe_camera`` (the ``auto`` source of ``serve``) or in ``health().last_error``.

``open_source(spec)`` picks the kind from a text spec (see there). ``PushSource`` (frames sent
by a browser from another process) lives in ``service.capture.push`` and follows the same contract.
"""

from __future__ import annotations

import contextlib
import enum
import math
import os
import socket
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Protocol, Self, runtime_checkable
from urllib.parse import urlsplit

import cv2
import numpy as np
from numpy.typing import NDArray

from service.frames import ImageFrame
from service.source_spec import STREAM_SCHEMES, file_path, source_kind
from service.urls import redact_url

__all__ = [
    "STREAM_SCHEMES",
    "Backoff",
    "CameraSource",
    "FileSource",
    "FrameSource",
    "SourceHealth",
    "SourceState",
    "StreamSource",
    "as_bgr",
    "open_source",
    "probe_camera",
    "quiet_opencv",
    "redact_url",
]

#: Frame interval assumed for a file whose container reports no usable fps.
DEFAULT_FPS = 30.0



class SourceState(enum.Enum):
    """Where a source stands; see the module docstring for the transitions."""

    OPENING = "opening"
    LIVE = "live"
    RECONNECTING = "reconnecting"
    ENDED = "ended"
    CLOSED = "closed"


@dataclass(frozen=True, slots=True)
class SourceHealth:
    """A snapshot of a source's health, cheap to take from any thread.

    ``last_error`` is the most recent problem (kept after a recovery; ``state`` says whether it
    is current). ``since_last_frame`` is seconds since the last frame was handed out (None
    before the first). ``reopen_count`` counts successful reopenings after an outage (a looping
    file's restarts are not outages). ``fps`` is the nominal rate the backend reports, when it
    reports one (for MJPEG over HTTP FFmpeg guesses 25). ``frame_size`` is (width, height) of
    the last frame. ``retry_in`` is seconds until the next reopen attempt while RECONNECTING.
    Push sources only: ``rejected`` counts frames refused as malformed (by ``push`` or at
    decoding), ``dropped`` frames discarded unread because the queue was full.
    """

    state: SourceState
    last_error: str = ""
    since_last_frame: float | None = None
    frames_read: int = 0
    reopen_count: int = 0
    fps: float | None = None
    frame_size: tuple[int, int] | None = None
    retry_in: float | None = None
    rejected: int = 0
    dropped: int = 0


@dataclass(frozen=True, slots=True)
class Backoff:
    """Reopen delays: ``initial`` seconds, times ``factor`` after each failure, at most ``maximum``."""

    initial: float = 0.5
    maximum: float = 10.0
    factor: float = 2.0

    def __post_init__(self) -> None:
        if not (0.0 < self.initial <= self.maximum) or self.factor < 1.0:
            raise ValueError(f"Backoff: expected 0 < initial <= maximum and factor >= 1, got {self}")

    def next(self, delay: float) -> float:
        """The delay to use after a failure that waited ``delay``."""
        return min(delay * self.factor, self.maximum)


@runtime_checkable
class FrameSource(Protocol):
    """What the capture worker needs from any frame source (module docstring: the contract)."""

    @property
    def name(self) -> str:
        """A short human-readable description, e.g. ``"file /data/walk.mp4"`` (no passwords)."""
        ...

    @property
    def live(self) -> bool:
        """True when frame times are ``time.monotonic()`` capture times (camera, stream, push)."""
        ...

    def read(self, timeout: float | None = None) -> ImageFrame | None:
        """The next frame, or None if none arrived within ``timeout`` seconds (None: wait)."""
        ...

    def health(self) -> SourceHealth:
        """A snapshot of the source's state and counters."""
        ...

    def close(self) -> None:
        """Release the source; later ``read`` calls return None. Idempotent."""
        ...


def as_bgr(image: NDArray[np.uint8] | None) -> NDArray[np.uint8] | None:
    """``image`` as uint8 BGR ``[H, W, 3]`` (grey and BGRA converted), or None if unusable."""
    if image is None or image.dtype != np.uint8 or image.size == 0:
        return None
    if image.ndim == 2:
        return np.asarray(cv2.cvtColor(image, cv2.COLOR_GRAY2BGR), dtype=np.uint8)
    if image.ndim == 3 and image.shape[2] == 4:
        return np.asarray(cv2.cvtColor(image, cv2.COLOR_BGRA2BGR), dtype=np.uint8)
    if image.ndim == 3 and image.shape[2] == 3:
        return image
    return None


class _OpenError(Exception):
    """Opening failed; the message is the reason shown in ``SourceHealth.last_error``."""


class _CaptureSource:
    """The reconnecting ``cv2.VideoCapture`` reader shared by camera, file and stream sources.

    Subclasses provide ``_open_capture`` (raise ``_OpenError`` with a reason), ``_frame_time``
    and, for files, ``_on_read_failure``.
    """

    live = True

    def __init__(self, name: str, *, backoff: Backoff | None) -> None:
        self._name = name
        self._backoff = backoff or Backoff()
        self._delay = self._backoff.initial
        self._lock = threading.Lock()  # guards the fields below for health()/close()
        self._io = threading.Lock()  # held around VideoCapture calls, so close() cannot race them
        self._closed = threading.Event()
        self._cap: cv2.VideoCapture | None = None
        self._state = SourceState.OPENING
        self._error = ""
        self._retry_at = 0.0  # monotonic time of the next open attempt
        self._ever_opened = False
        self._outage = False  # set when lost/failed after having been open
        self._reopens = 0
        self._index = 0
        self._last_t: float | None = None
        self._last_frame_at: float | None = None
        self._fps: float | None = None
        self._size: tuple[int, int] | None = None
        self._pass_frames = 0  # frames read since the capture was (re)opened

    # -- public API ------------------------------------------------------------------------

    @property
    def name(self) -> str:
        return self._name

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self._name!r}, state={self._state.value})"

    def read(self, timeout: float | None = None) -> ImageFrame | None:
        """The next frame, or None when none came within ``timeout`` seconds (None: no limit)."""
        deadline = None if timeout is None else time.monotonic() + max(0.0, timeout)
        while True:
            if self._state in (SourceState.ENDED, SourceState.CLOSED):
                return None
            if self._cap is None:
                now = time.monotonic()
                wait = self._retry_at - now
                if wait > 0.0:
                    if deadline is not None:
                        wait = min(wait, deadline - now)
                        if wait <= 0.0:
                            return None
                    if self._closed.wait(wait):
                        return None
                    continue
                self._try_open()
            else:
                frame = self._grab()
                if frame is not None:
                    return frame
            if deadline is not None and time.monotonic() >= deadline:
                return None

    def health(self) -> SourceHealth:
        with self._lock:
            now = time.monotonic()
            since = None if self._last_frame_at is None else now - self._last_frame_at
            retry = (max(0.0, self._retry_at - now)
                     if self._state is SourceState.RECONNECTING and self._cap is None else None)
            return SourceHealth(state=self._state, last_error=self._error, since_last_frame=since,
                                frames_read=self._index, reopen_count=self._reopens, fps=self._fps,
                                frame_size=self._size, retry_in=retry)

    def close(self) -> None:
        self._closed.set()
        with self._io:
            cap, self._cap = self._cap, None
            if cap is not None:
                cap.release()
            with self._lock:
                self._state = SourceState.CLOSED

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    # -- subclass hooks --------------------------------------------------------------------

    def _open_capture(self) -> cv2.VideoCapture:
        raise NotImplementedError

    def _frame_time(self, cap: cv2.VideoCapture, grabbed_at: float) -> float:
        return grabbed_at

    def _on_read_failure(self) -> None:
        """A grab/retrieve failed on an open capture: live sources have lost their device."""
        self._fail(f"lost {self._name}: no frame (unplugged, stopped or stream ended)")

    # -- machinery -------------------------------------------------------------------------

    def _try_open(self) -> None:
        with self._io:
            if self._closed.is_set():
                return
            try:
                cap = self._open_capture()
            except _OpenError as e:
                self._fail(str(e))
                return
            except Exception as e:  # an OpenCV error must not escape read()
                self._fail(f"cannot open {self._name}: {type(e).__name__}: {e}")
                return
            fps = cap.get(cv2.CAP_PROP_FPS)
            self._cap = cap
            self._pass_frames = 0
            with self._lock:
                self._fps = fps if math.isfinite(fps) and fps > 0.0 else None
                if self._outage:
                    self._reopens += 1
                self._outage = False
                self._ever_opened = True
                self._state = SourceState.LIVE

    def _fail(self, reason: str) -> None:
        """Release the capture, report ``reason`` and schedule a reopen after the backoff delay."""
        if self._cap is not None:
            self._cap.release()
            self._cap = None
        with self._lock:
            self._error = reason
            self._state = SourceState.RECONNECTING
            self._retry_at = time.monotonic() + self._delay
            self._delay = self._backoff.next(self._delay)
            self._outage = self._ever_opened

    def _grab(self) -> ImageFrame | None:
        with self._io:
            cap = self._cap
            if cap is None:
                return None
            try:
                image: NDArray[np.uint8] | None = None
                ok = cap.grab()
                grabbed_at = time.monotonic()
                if ok:
                    ok, raw = cap.retrieve()
                    image = as_bgr(np.asarray(raw)) if ok and raw is not None else None
                t = self._frame_time(cap, grabbed_at) if image is not None else 0.0
            except Exception as e:  # e.g. cv2.error from a broken backend
                self._fail(f"lost {self._name}: {type(e).__name__}: {e}")
                return None
            if image is None:
                self._on_read_failure()
                return None
            with self._lock:
                frame = ImageFrame(image=image, t=t, index=self._index)
                self._index += 1
                self._pass_frames += 1
                self._last_t = t
                self._last_frame_at = grabbed_at
                self._size = (int(image.shape[1]), int(image.shape[0]))
                self._delay = self._backoff.initial
                self._state = SourceState.LIVE
            return frame


class CameraSource(_CaptureSource):
    """A local camera: an index (0, 1, ...) or a device path (``/dev/video0``).

    ``width``/``height``/``fps`` are requests (the driver may pick the nearest mode; the mode
    in effect shows in ``health()``). Times are ``time.monotonic()`` when a frame was grabbed.
    ``api`` is the OpenCV backend: by default V4L2 on Linux (this wheel's FFmpeg has no
    libavdevice, so it cannot open cameras), ``cv2.CAP_ANY`` elsewhere.
    """

    def __init__(self, device: int | str, *, width: int | None = None, height: int | None = None,
                 fps: float | None = None, api: int | None = None,
                 backoff: Backoff | None = None) -> None:
        if isinstance(device, int) and device < 0:
            raise ValueError(f"CameraSource: expected a camera index >= 0, got {device}")
        for label, value in (("width", width), ("height", height), ("fps", fps)):
            if value is not None and not value > 0:
                raise ValueError(f"CameraSource: {label} must be > 0, got {value}")
        self.device = device
        self._request = [(cv2.CAP_PROP_FRAME_WIDTH, width), (cv2.CAP_PROP_FRAME_HEIGHT, height),
                         (cv2.CAP_PROP_FPS, fps)]
        self._api = api if api is not None else (cv2.CAP_V4L2 if sys.platform.startswith("linux")
                                                 else cv2.CAP_ANY)
        super().__init__(f"camera {device}", backoff=backoff)

    def _device_path(self) -> str | None:
        if isinstance(self.device, str):
            return self.device
        return f"/dev/video{self.device}" if sys.platform.startswith("linux") else None

    def _open_capture(self) -> cv2.VideoCapture:
        path = self._device_path()
        if path is not None and not os.path.exists(path):
            raise _OpenError(f"cannot open camera {self.device}: no such device ({path})")
        with quiet_opencv():
            cap = cv2.VideoCapture(self.device, self._api)
        if not cap.isOpened():
            cap.release()
            raise _OpenError(f"cannot open camera {self.device}: busy, not a capture device, "
                             "or no permission")
        for prop, value in self._request:
            if value is not None:
                cap.set(prop, float(value))
        return cap


class StreamSource(_CaptureSource):
    """A network stream (RTSP, HTTP(S) MJPEG or video, UDP, TCP) through OpenCV's FFmpeg backend.

    Times are ``time.monotonic()`` when a frame was grabbed. ``open_timeout``/``read_timeout``
    (seconds) bound how long OpenCV may block on a dead server. FFmpeg options that OpenCV takes
    only process-wide (e.g. RTSP over TCP) go in ``OPENCV_FFMPEG_CAPTURE_OPTIONS``, e.g.
    ``rtsp_transport;tcp``.
    """

    def __init__(self, url: str, *, open_timeout: float = 5.0, read_timeout: float = 5.0,
                 backoff: Backoff | None = None) -> None:
        parts = urlsplit(url)
        if parts.scheme.lower() not in STREAM_SCHEMES or not parts.hostname:
            raise ValueError(f"StreamSource: expected a {'/'.join(STREAM_SCHEMES)} URL with a "
                             f"host, got {redact_url(url)!r}")
        if not (open_timeout > 0 and read_timeout > 0):
            raise ValueError("StreamSource: open_timeout and read_timeout must be > 0")
        self.url = url
        self._params = [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, round(open_timeout * 1000),
                        cv2.CAP_PROP_READ_TIMEOUT_MSEC, round(read_timeout * 1000)]
        self._probe_timeout = min(open_timeout, 1.0)
        super().__init__(f"stream {redact_url(url)}", backoff=backoff)

    def _open_capture(self) -> cv2.VideoCapture:
        cap = cv2.VideoCapture(self.url, cv2.CAP_FFMPEG, self._params)
        if not cap.isOpened():
            cap.release()
            why = _probe_tcp(self.url, self._probe_timeout) or "no readable video stream there"
            raise _OpenError(f"cannot open {self._name}: {why}")
        return cap


class FileSource(_CaptureSource):
    """A video file, read as fast as asked (pace it with ``LatestFrameGrabber(pace=True)``).

    Times are media timestamps in seconds (module docstring), ``live`` is False. With ``loop``
    the file is reopened at its end and its times go on; without it the source becomes ENDED.
    A file that is missing (or deleted before a loop's reopening) is RECONNECTING with
    ``"cannot open <path>: no such file"`` until it appears; it then starts from its beginning.
    """

    live = False

    def __init__(self, path: str | os.PathLike[str], *, loop: bool = False,
                 backoff: Backoff | None = None) -> None:
        self.path = Path(path)
        self.loop = loop
        self.passes = 0  # completed passes through the file
        self._pass_last_media: float | None = None
        self._offset = 0.0
        super().__init__(f"file {self.path}", backoff=backoff)

    def _open_capture(self) -> cv2.VideoCapture:
        if not self.path.exists():
            raise _OpenError(f"cannot open {self.path}: no such file")
        if self.path.is_dir():
            raise _OpenError(f"cannot open {self.path}: is a directory")
        cap = cv2.VideoCapture(str(self.path), cv2.CAP_FFMPEG)
        if not cap.isOpened():
            cap.release()
            raise _OpenError(f"cannot open {self.path}: not a readable video (or no permission)")
        self._pass_last_media = None
        return cap

    def _interval(self) -> float:
        return 1.0 / (self._fps or DEFAULT_FPS)

    def _frame_time(self, cap: cv2.VideoCapture, grabbed_at: float) -> float:
        media = cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
        previous = self._pass_last_media
        if not (math.isfinite(media) and media >= 0.0 and (previous is None or media > previous)):
            media = 0.0 if previous is None else previous + self._interval()
        if previous is None:  # first frame of this pass: continue after the last frame sent
            self._offset = 0.0 if self._last_t is None else self._last_t + self._interval() - media
        self._pass_last_media = media
        return self._offset + media

    def _on_read_failure(self) -> None:
        if self._pass_frames == 0:
            self._fail(f"cannot read {self.path}: no frame could be decoded")
            return
        assert self._cap is not None
        self._cap.release()
        self._cap = None
        self.passes += 1
        with self._lock:
            if self.loop:
                self._retry_at = 0.0  # reopen now; a failure there is an outage like any other
            else:
                self._state = SourceState.ENDED


_DEFAULT_PORTS = {"rtsp": 554, "rtsps": 322, "http": 80, "https": 443}


def _probe_tcp(url: str, timeout: float) -> str | None:
    """Why a TCP connection to ``url``'s server fails ("connection refused", ...), or None."""
    parts = urlsplit(url)
    scheme = parts.scheme.lower()
    try:
        port = parts.port or _DEFAULT_PORTS.get(scheme)
    except ValueError:
        return "bad port in URL"
    if scheme == "udp" or parts.hostname is None or port is None:
        return None
    try:
        with socket.create_connection((parts.hostname, port), timeout=timeout):
            return None
    except socket.gaierror:
        return f"unknown host {parts.hostname}"
    except ConnectionRefusedError:
        return f"connection refused by {parts.hostname}:{port}"
    except TimeoutError:
        return f"no answer from {parts.hostname}:{port} within {timeout:g} s"
    except OSError as e:
        return f"cannot connect to {parts.hostname}:{port}: {e.strerror or e}"


@contextlib.contextmanager
def quiet_opencv() -> Iterator[None]:
    """OpenCV's own log silenced inside the block (process-wide), then restored: its warnings
    about a camera that cannot be opened would otherwise reach stderr on every start."""
    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    try:
        yield
    finally:
        cv2.utils.logging.setLogLevel(level)


def probe_camera(device: int | str = 0, *, api: int | None = None) -> str | None:
    """None when the local camera ``device`` opens and gives a frame, else why not, in a few
    words (``"no such device (/dev/video0)"``). OpenCV's own warnings are silenced (the caller
    says once what happened); on Linux a missing device node is found without asking OpenCV."""
    camera = CameraSource(device, api=api)
    path = camera._device_path()
    if path is not None and not os.path.exists(path):
        return f"no such device ({path})"
    with quiet_opencv():
        cap = cv2.VideoCapture(device, camera._api)
        try:
            if not cap.isOpened():
                return "busy, not a capture device, or no permission"
            if not cap.read()[0]:
                return "it opened but gave no frame"
        finally:
            cap.release()
    return None


def open_source(spec: str | int, *, loop: bool = False, width: int | None = None,
                height: int | None = None, fps: float | None = None,
                backoff: Backoff | None = None) -> CameraSource | StreamSource | FileSource:
    """Build a source from a text spec (a command-line flag or setting).

    - an integer (``0``, ``"1"``) or a ``/dev/video*`` / ``/dev/v4l/...`` path -> ``CameraSource``
      (``width``/``height``/``fps`` are requests for it);
    - a URL with scheme ``rtsp``, ``rtsps``, ``http``, ``https``, ``udp`` or ``tcp`` ->
      ``StreamSource``;
    - ``file://PATH`` or anything else -> ``FileSource`` (``loop`` applies only here).

    ``service.source_spec.source_kind`` decides the kind. Raises ``ValueError`` for a spec that
    cannot be meant (empty, another URL scheme, ``demo``/``push``/``replay:``, which the worker
    builds itself, options that do not apply to its kind). A file that does not exist is *not*
    an error here: it may appear later, so the source reports it (RECONNECTING) and keeps trying.
    """
    text = str(spec).strip()
    if not text:
        raise ValueError("open_source: empty source spec")
    kind = source_kind(text)
    camera_opts = any(v is not None for v in (width, height, fps))
    if kind == "camera":
        if loop:
            raise ValueError(f"open_source: loop applies to files, not to camera {text}")
        return CameraSource(int(text) if text.isdigit() else text, width=width, height=height,
                            fps=fps, backoff=backoff)
    if camera_opts:
        raise ValueError(f"open_source: width/height/fps apply to cameras, not to {redact_url(text)!r}")
    if kind == "stream":
        if loop:
            raise ValueError(f"open_source: loop applies to files, not to {redact_url(text)!r}")
        return StreamSource(text, backoff=backoff)
    if kind == "file":
        return FileSource(file_path(text), loop=loop, backoff=backoff)
    raise ValueError(f"open_source: {text!r} names a {kind} source, which the worker builds itself; "
                     "expected a camera, a stream URL or a file")
