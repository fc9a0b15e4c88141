"""Newest-frame policy: read a source on a thread and keep only its newest frame.

The estimator takes frames with ``get``; when it is slower than the source, the frames it never
saw are overwritten and counted as ``dropped``, so latency stays at one frame instead of growing
with a queue. ``pace=True`` makes a file behave like a camera: each frame is released at its media
time (start + ``frame.t - first t``), so a slow consumer drops frames instead of slowing the video.
Live sources (camera, stream, push) are never paced: their frames are released as read.

The grabber does not own the source: ``stop()`` it, then ``close()`` the source.
"""

from __future__ import annotations

import enum
import threading
import time
from types import TracebackType
from typing import Self

from service.capture.sources import FrameSource, SourceState
from service.frames import ImageFrame

__all__ = ["GrabberState", "LatestFrameGrabber"]


class GrabberState(enum.Enum):
    """RUNNING -> FINISHED (the source ended or was closed, or the reader failed) or STOPPED."""

    RUNNING = "running"
    FINISHED = "finished"
    STOPPED = "stopped"


class LatestFrameGrabber:
    """A daemon thread reading ``source`` continuously; ``get`` returns the newest untaken frame.

    ``poll`` bounds each ``source.read`` so ``stop()`` is prompt (a read blocked inside OpenCV,
    e.g. on a dead stream, ends within that stream's read timeout). When paced and more than
    ``max_lag`` seconds behind the media clock (after an outage, or a decoder slower than the
    video), the clock is re-anchored instead of releasing a burst of stale frames.
    """

    def __init__(self, source: FrameSource, *, pace: bool, poll: float = 0.1,
                 max_lag: float = 0.5) -> None:
        if not (poll > 0 and max_lag > 0):
            raise ValueError(f"LatestFrameGrabber: poll and max_lag must be > 0, got {poll}, {max_lag}")
        self.source = source
        self.paced = pace and not source.live
        self._poll = poll
        self._max_lag = max_lag
        self._cond = threading.Condition()
        self._slot: ImageFrame | None = None
        self._frames_in = 0
        self._dropped = 0
        self._taken = 0
        self._state = GrabberState.RUNNING
        self._error: str = ""
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"grabber {source.name}", daemon=True)
        self._thread.start()

    @property
    def frames_in(self) -> int:
        """Frames read from the source and offered to the consumer."""
        return self._frames_in

    @property
    def dropped(self) -> int:
        """Frames overwritten by a newer one before ``get`` took them."""
        return self._dropped

    @property
    def taken(self) -> int:
        """Frames handed out by ``get``."""
        return self._taken

    @property
    def state(self) -> GrabberState:
        return self._state

    @property
    def error(self) -> str:
        """Why the reader thread failed ("" unless a source broke its never-raise contract)."""
        return self._error

    def get(self, timeout: float | None = None) -> ImageFrame | None:
        """The newest frame not yet taken, waiting up to ``timeout`` s; None on timeout or end."""
        with self._cond:
            self._cond.wait_for(lambda: self._slot is not None or self._state is not GrabberState.RUNNING,
                                timeout)
            frame, self._slot = self._slot, None
            if frame is not None:
                self._taken += 1
            return frame

    def stop(self, timeout: float = 1.0) -> bool:
        """Stop the thread and wait up to ``timeout`` s for it; True when it has ended."""
        self._stop.set()
        self._thread.join(timeout)
        with self._cond:
            if self._state is GrabberState.RUNNING:
                self._state = GrabberState.STOPPED
            self._cond.notify_all()
        return not self._thread.is_alive()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()

    def _run(self) -> None:
        anchor: float | None = None  # monotonic time of media time 0, when paced
        try:
            while not self._stop.is_set():
                frame = self.source.read(timeout=self._poll)
                if frame is None:
                    if self.source.health().state in (SourceState.ENDED, SourceState.CLOSED):
                        break
                    continue
                if self.paced:
                    now = time.monotonic()
                    if anchor is None or now - (anchor + frame.t) > self._max_lag:
                        anchor = now - frame.t
                    wait = anchor + frame.t - now
                    if wait > 0 and self._stop.wait(wait):
                        break
                with self._cond:
                    if self._slot is not None:
                        self._dropped += 1
                    self._slot = frame
                    self._frames_in += 1
                    self._cond.notify_all()
        except Exception as e:  # a broken source must not kill the process silently
            self._error = f"{type(e).__name__}: {e}"
        finally:
            with self._cond:
                if self._state is GrabberState.RUNNING:
                    self._state = (GrabberState.STOPPED if self._stop.is_set() and not self._error
                                   else GrabberState.FINISHED)
                self._cond.notify_all()
