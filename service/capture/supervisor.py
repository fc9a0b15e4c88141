"""Supervision of the capture/inference worker process, from the service's side.

``WorkerSupervisor`` owns the shared-memory ring (it creates and, on ``close``, unlinks it), starts
the worker process (spawn), restarts it with backoff when it dies, and keeps its newest
``WorkerReport``. Nothing here blocks on a camera or a model: ``health()`` and ``reader()`` are
cheap and safe to call from an event loop; ``start``/``stop``/``switch`` take at most a few
seconds (a worker is asked to stop, then terminated, then killed) and belong in a thread
executor when called from async code.

States: STOPPED -> STARTING -> RUNNING; RUNNING -> ENDED (the source ended: a file without loop,
a replay's end; no restart); RUNNING/STARTING -> BACKOFF when the worker died or could not
start (it is restarted after the backoff delay: 1 s doubling to 30 s, reset after 30 s of
running); any -> STOPPING -> STOPPED on ``stop``; CLOSED after ``close`` (the ring is gone).
A worker that stops reporting (hung in a driver or a model) is killed and restarted like a
dead one: after ``stall_after_s`` of silence while running, ``STARTUP_GRACE_S`` while starting.

With ``WorkerConfig.preview`` the supervisor also owns the preview slot
(``jointangles-<instance>-preview``, service/shm/preview.py): created with the first worker that
needs it, kept across restarts, removed on ``close``.
"""

from __future__ import annotations

import contextlib
import enum
import multiprocessing
import queue
import threading
import time
from dataclasses import dataclass, replace
from types import TracebackType
from typing import Any, Self

from service.capture.push import PushChannel
from service.capture.sources import Backoff
from service.capture.worker import EXIT_FATAL, WorkerConfig, WorkerReport, run_worker
from service.frames import StreamInfo
from service.shm.preview import PreviewReader, PreviewSlot
from service.shm.ring_buffer import RingReader, RotationRing

__all__ = ["WorkerHealth", "WorkerState", "WorkerSupervisor"]

_CTX = multiprocessing.get_context("spawn")
RESTART_BACKOFF = Backoff(initial=1.0, maximum=30.0)
HEALTHY_AFTER_S = 30.0
#: A running worker that sends no report for this long is taken for hung and restarted (a
#: starting one gets STARTUP_GRACE_S: loading a model can take a while).
STALL_AFTER_S, STARTUP_GRACE_S = 15.0, 120.0


class WorkerState(enum.Enum):
    STOPPED = "stopped"
    STARTING = "starting"
    RUNNING = "running"
    BACKOFF = "backoff"
    ENDED = "ended"
    STOPPING = "stopping"
    CLOSED = "closed"


@dataclass(frozen=True, slots=True)
class WorkerHealth:
    """The supervisor's view: its state, restarts and the worker's newest report."""

    state: WorkerState
    config: WorkerConfig
    pid: int | None
    restarts: int
    last_error: str
    report: WorkerReport | None
    report_age_s: float | None
    retry_in_s: float | None
    ring: str

    @property
    def stream(self) -> StreamInfo | None:
        return None if self.report is None else self.report.stream


class WorkerSupervisor:
    """Runs one worker for ``config`` and owns the ring it writes (see module docstring).

    ``instance`` names the ring (``jointangles-<instance>-rotations``); a stale ring of that name
    left by a crash is removed. A ``"push"`` source gets a ``PushChannel`` that lives as long as
    the supervisor (``push()`` feeds it), so pushed frames survive a worker restart.
    """

    def __init__(self, config: WorkerConfig | None = None, *, instance: str = "default", slots: int = 64,
                 max_segments: int = 128, max_keypoints: int = 128,
                 backoff: Backoff = RESTART_BACKOFF, stall_after_s: float = STALL_AFTER_S) -> None:
        self._config = config or WorkerConfig()
        self._stall_after = stall_after_s
        self._ring = RotationRing.create(instance, slots=slots, max_segments=max_segments,
                                         max_keypoints=max_keypoints)
        self._instance = instance
        self._preview: PreviewSlot | None = None
        self._backoff = backoff
        self._push: PushChannel | None = None
        self._lock = threading.RLock()
        self._state = WorkerState.STOPPED
        self._proc: Any = None
        self._stop_event: Any = None
        self._reports: Any = None
        self._report: WorkerReport | None = None
        self._report_at: float | None = None
        self._restarts = 0
        self._last_error = ""
        self._delay = backoff.initial
        self._retry_at: float | None = None
        self._started_at = 0.0
        self._monitor_stop = threading.Event()
        self._monitor = threading.Thread(target=self._watch, name="worker supervisor", daemon=True)
        self._monitor.start()

    # -- public API -------------------------------------------------------------------------
    @property
    def ring_name(self) -> str:
        return self._ring.name

    @property
    def config(self) -> WorkerConfig:
        return self._config

    def start(self) -> None:
        """Start the worker (no-op while one is running or starting)."""
        with self._lock:
            self._check_open()
            if self._state in (WorkerState.RUNNING, WorkerState.STARTING):
                return
            self._delay = self._backoff.initial
            self._spawn()

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the worker: ask, then terminate, then kill; no restart until ``start``."""
        with self._lock:
            if self._state is WorkerState.CLOSED:
                return
            self._state = WorkerState.STOPPING
            self._retry_at = None
            proc, event = self._proc, self._stop_event
        if proc is not None:
            event.set()
            proc.join(timeout)
            if proc.is_alive():
                proc.terminate()
                proc.join(2.0)
            if proc.is_alive():
                proc.kill()
                proc.join(2.0)
        with self._lock:
            self._drain()
            self._release_ipc()
            self._proc = None
            self._state = WorkerState.STOPPED

    def switch(self, **changes: Any) -> WorkerConfig:
        """Restart the worker with ``WorkerConfig`` fields changed, e.g. ``switch(source="0")``."""
        new = replace(self._config, **changes)
        self.stop()
        with self._lock:
            self._config = new
            self._restarts = 0
            self._last_error = ""
        self.start()
        return new

    def push(self, jpeg: bytes, t: float) -> None:
        """Hand a JPEG frame (captured at monotonic ``t``) to a ``"push"`` worker."""
        channel = self._push
        if channel is None or self._config.source != "push":
            raise ValueError("push: the worker's source is not 'push'")
        channel.push(jpeg, t)

    def health(self) -> WorkerHealth:
        with self._lock:
            now = time.monotonic()
            return WorkerHealth(
                state=self._state, config=self._config,
                pid=None if self._proc is None else self._proc.pid, restarts=self._restarts,
                last_error=self._last_error, report=self._report,
                report_age_s=None if self._report_at is None else now - self._report_at,
                retry_in_s=None if self._retry_at is None else max(0.0, self._retry_at - now),
                ring=self._ring.name)

    def reader(self) -> RingReader:
        """A new reader of the ring (close it when done)."""
        return RingReader.attach(self._ring.name)

    def preview_reader(self) -> PreviewReader | None:
        """A new reader of the preview slot (close it when done); None when no worker with
        ``preview`` was started."""
        with self._lock:
            slot = self._preview
            if slot is None or self._state is WorkerState.CLOSED:
                return None
            return PreviewReader.attach(slot.name)

    def close(self) -> None:
        """Stop the worker and remove the ring; the supervisor cannot be used afterwards."""
        if self._state is WorkerState.CLOSED:
            return
        self.stop()
        self._monitor_stop.set()
        self._monitor.join(2.0)
        with self._lock:
            self._state = WorkerState.CLOSED
            if self._push is not None:
                self._push.close()
            if self._preview is not None:
                self._preview.close()
            self._ring.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    # -- internals --------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._state is WorkerState.CLOSED:
            raise RuntimeError("WorkerSupervisor: used after close()")

    def _release_ipc(self) -> None:
        """Close the last incarnation's queue and event, so their semaphores are unlinked now
        rather than reported as leaked at interpreter exit (caller holds the lock)."""
        if self._reports is not None:
            with contextlib.suppress(Exception):
                self._reports.close()
                self._reports.join_thread()
        self._reports = None
        self._stop_event = None

    def _spawn(self) -> None:
        """Start a new worker incarnation (caller holds the lock)."""
        self._release_ipc()
        if self._config.source == "push" and self._push is None:
            self._push = PushChannel(context=_CTX)
        if self._config.preview and self._preview is None:
            self._preview = PreviewSlot.create(self._instance)
        self._stop_event = _CTX.Event()
        self._reports = _CTX.Queue(maxsize=8)  # a fresh queue: a killed worker may leave a torn one
        self._proc = _CTX.Process(
            target=run_worker, name=f"jointangles worker ({self._config.describe()})",
            args=(self._config, self._ring.name, self._stop_event, self._reports,
                  self._push if self._config.source == "push" else None,
                  self._preview.name if self._config.preview and self._preview is not None else None),
            daemon=True)
        self._proc.start()
        self._state = WorkerState.STARTING
        self._started_at = time.monotonic()
        self._retry_at = None

    def _drain(self) -> None:
        """Keep the newest report (caller holds the lock)."""
        if self._reports is None:
            return
        while True:
            try:
                report: WorkerReport = self._reports.get_nowait()
            except (queue.Empty, OSError, EOFError, ValueError):
                return
            self._report, self._report_at = report, time.monotonic()
            if report.error:
                self._last_error = report.error

    def _watch(self) -> None:
        while not self._monitor_stop.wait(0.1):
            with self._lock:
                self._tick()

    def _tick(self) -> None:
        """One supervision step (caller holds the lock)."""
        state = self._state
        if state in (WorkerState.STARTING, WorkerState.RUNNING):
            self._drain()
            report = self._report
            if state is WorkerState.STARTING and report is not None and report.pid == self._proc.pid \
                    and not report.error:
                self._state = WorkerState.RUNNING
            if not self._proc.is_alive():
                self._on_exit(self._proc.exitcode)
            elif self._stalled():
                self._last_error = f"worker {self._proc.pid} stalled: no report for {self._silence():.0f} s"
                self._proc.kill()
                self._proc.join(2.0)
                self._on_exit(self._proc.exitcode, keep_error=True)
            elif time.monotonic() - self._started_at > HEALTHY_AFTER_S:
                self._delay = self._backoff.initial
        elif state is WorkerState.BACKOFF and self._retry_at is not None \
                and time.monotonic() >= self._retry_at:
            self._spawn()

    def _silence(self) -> float:
        """Seconds since this incarnation's last report (or since it started)."""
        since = self._started_at if self._report_at is None else max(self._report_at, self._started_at)
        return time.monotonic() - since

    def _stalled(self) -> bool:
        limit = self._stall_after if self._state is WorkerState.RUNNING else STARTUP_GRACE_S
        return self._silence() > limit

    def _on_exit(self, code: int | None, *, keep_error: bool = False) -> None:
        self._drain()  # the report a dying worker sent just before it exited
        report = self._report
        if code == 0 and report is not None and report.finished and report.pid == self._proc.pid:
            self._state = WorkerState.ENDED
            self._proc = None
            return
        if not keep_error and (code != EXIT_FATAL or not self._last_error):
            how = f"killed by signal {-code}" if code is not None and code < 0 else f"exit code {code}"
            self._last_error = f"worker {self._proc.pid} died ({how})"
        self._restarts += 1
        self._state = WorkerState.BACKOFF
        self._retry_at = time.monotonic() + self._delay
        self._delay = self._backoff.next(self._delay)
        self._proc = None
