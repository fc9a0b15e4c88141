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

``PushWorker`` is a supervisor of one ``"push"`` worker for a browser camera: the service hands it
one JPEG at a time and polls for its result (see the class). This module is the web server's
only way into the capture side, so it also re-exports ``WorkerConfig``, ``check_jpeg`` and ``MAX_PIXELS``.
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

from service.capture.estimators import DEFAULT_ESTIMATOR
from service.capture.push import DEFAULT_MAX_BYTES, MAX_PIXELS, PushChannel, check_jpeg
from service.capture.sources import Backoff
from service.capture.worker import EXIT_FATAL, WorkerConfig, WorkerReport, run_worker
from service.frames import RotationFrame, StreamInfo
from service.shm.preview import PreviewReader, PreviewSlot
from service.shm.ring_buffer import RingReader, RotationRing, remove_stale_ring, ring_name
from service.shm.segments import sweep_stale

__all__ = [
    "DEFAULT_MAX_BYTES",
    "MAX_PIXELS",
    "PushResult",
    "PushWorker",
    "PushWorkerError",
    "WorkerConfig",
    "WorkerHealth",
    "WorkerState",
    "WorkerSupervisor",
    "check_jpeg",
    "push_instance",
    "sweep_push_rings",
]

_CTX = multiprocessing.get_context("spawn")
RESTART_BACKOFF = Backoff(initial=1.0, maximum=30.0)
HEALTHY_AFTER_S = 30.0
#: A browser camera's worker is restarted sooner: someone is waiting in front of the camera.
PUSH_RESTART_BACKOFF = Backoff(initial=0.5, maximum=5.0)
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
    left by a crash is removed. A ``"push"`` source gets a fresh ``PushChannel`` with each worker
    incarnation (``push()`` feeds it): a worker killed inside ``Queue.get`` leaves the old
    channel's lock held for good, so frames pushed before a restart are lost, never stuck.
    """

    def __init__(self, config: WorkerConfig | None = None, *, instance: str = "default", slots: int = 64,
                 max_segments: int = 128, max_keypoints: int = 128,
                 backoff: Backoff = RESTART_BACKOFF, stall_after_s: float = STALL_AFTER_S,
                 push_max_pixels: int = MAX_PIXELS) -> None:
        self._config = config or WorkerConfig()
        self._push_max_pixels = push_max_pixels  # a "push" source's JPEG limit (width x height)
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

    @property
    def push_refused(self) -> int:
        """``push`` calls refused by the cheap checks (the source's ``rejected`` counts them too)."""
        channel = self._push
        return 0 if channel is None else channel.refused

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
        if self._config.source == "push":
            if self._push is not None:
                self._push.close()
            self._push = PushChannel(context=_CTX, max_pixels=self._push_max_pixels)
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



def push_instance(base: str, n: int) -> str:
    """The instance name of a service's ``n``-th push worker, ``<base>-cam<n>`` (``base`` is cut
    so that the name stays within the 32 characters an instance may have)."""
    suffix = f"-cam{n}"
    name = f"{base[:32 - len(suffix)].rstrip('-')}{suffix}"
    ring_name(name)  # ValueError for a base that cannot name shared memory
    return name


def sweep_push_rings(base: str) -> list[str]:
    """Remove the rings of ``base``'s push workers that a crashed service left behind (those whose
    owner is still alive stay); the names removed."""
    prefix = push_instance(base, 0).removesuffix("-cam0")
    return sweep_stale(f"jointangles-{prefix}-cam*-rotations", remove_stale_ring)


class PushWorkerError(RuntimeError):
    """A push worker could not start (the message says why: the worker's own error, or a timeout)."""


@dataclass(frozen=True, slots=True)
class PushResult:
    """What ``PushWorker.poll`` found: the frames the worker wrote since the last poll, and, when
    the frame in flight will never come back, why (``failed``; the worker refused it or died)."""

    frames: list[RotationFrame]
    failed: str = ""


class PushWorker:
    """One worker process that estimates JPEGs handed to it one at a time (a browser camera).

    Made in the web process, one per camera connection: it owns a ``WorkerSupervisor`` of a
    ``"push"`` worker with its own ring (``instance`` names both, so connections never share
    shared memory). ``start()`` (blocking, seconds: the model loads) returns the stream's
    ``StreamInfo``; then ``submit(jpeg, t)`` pushes one frame while none is in flight and
    ``poll()`` (cheap, never blocks) returns the frames written to the ring since its previous
    call; the frame in flight is done when a frame with its ``t`` comes back, or when ``poll``
    says it failed: the worker refused it (it did not decode; the reason comes from the worker's
    next report, within ``report_every``) or the worker died, in which case the supervisor
    restarts it (``restarts``; ``ready`` is False until the new one runs). ``close()`` stops the
    worker and removes its ring (blocking, at most a few seconds).
    """

    def __init__(self, instance: str, *, estimator: str = DEFAULT_ESTIMATOR, report_every: float = 0.1,
                 backoff: Backoff = PUSH_RESTART_BACKOFF, max_pixels: int = MAX_PIXELS) -> None:
        config = WorkerConfig(source="push", estimator=estimator, report_every=report_every)
        self._sup = WorkerSupervisor(config, instance=instance, slots=16, max_segments=64,
                                     max_keypoints=64, backoff=backoff, push_max_pixels=max_pixels)
        self._reader: RingReader | None = None
        self._inflight: tuple[float, int | None] | None = None  # (t, pid of the worker it went to)
        self._rejected: dict[int, int] = {}  # worker pid -> frames its source refused, as last seen

    @property
    def ring_name(self) -> str:
        return self._sup.ring_name

    @property
    def busy(self) -> bool:
        """A frame is in flight: ``submit`` must wait for ``poll`` to finish it."""
        return self._inflight is not None

    @property
    def ready(self) -> bool:
        """The worker runs (False while it restarts after dying)."""
        return self._sup.health().state is WorkerState.RUNNING

    @property
    def restarts(self) -> int:
        return self._sup.health().restarts

    def health(self) -> WorkerHealth:
        return self._sup.health()

    def start(self, timeout: float = 60.0) -> StreamInfo:
        """Start the worker and wait until it has published its stream (PushWorkerError if it
        could not start within ``timeout`` seconds)."""
        self._sup.start()
        self._reader = self._sup.reader()
        deadline = time.monotonic() + timeout
        while True:
            self._reader.read_new()  # brings the reader's view of the stream up to date
            info = self._reader.stream
            health = self._sup.health()
            if info is not None and health.state is WorkerState.RUNNING:
                self._inflight = None
                return info
            if health.state is WorkerState.BACKOFF:
                raise PushWorkerError(health.last_error or "the worker died while starting")
            if time.monotonic() > deadline:
                raise PushWorkerError(f"the worker did not start within {timeout:g} s")
            time.sleep(0.02)

    def submit(self, jpeg: bytes, t: float) -> None:
        """Hand one JPEG (captured at ``t``) to the worker; ValueError when it is refused."""
        if self._inflight is not None:
            raise RuntimeError("PushWorker.submit: a frame is still in flight (poll until it is done)")
        self._sup.push(jpeg, t)
        self._inflight = (float(t), self._sup.health().pid)

    def poll(self) -> PushResult:
        """The frames written since the last poll, and whether the frame in flight failed."""
        if self._reader is None:
            raise RuntimeError("PushWorker.poll: call start() first")
        frames, _ = self._reader.read_new()
        inflight = self._inflight
        if inflight is None:
            return PushResult(frames)
        if any(f.t >= inflight[0] for f in frames):
            self._inflight = None
            return PushResult(frames)
        health = self._sup.health()
        if health.pid != inflight[1] or health.state is not WorkerState.RUNNING:
            self._inflight = None  # the next worker gets a fresh channel: this frame is gone
            return PushResult(frames, f"the estimator's worker process died ({health.last_error}); "
                                      "it is being restarted")
        report = health.report
        if report is not None and report.pid == inflight[1] and report.source is not None:
            refused = report.source.rejected - self._sup.push_refused
            if refused > self._rejected.get(report.pid, 0):
                self._rejected[report.pid] = refused
                self._inflight = None
                reason = report.source.last_error.removeprefix("frame rejected: ")
                return PushResult(frames, f"jpeg: {reason}")
        return PushResult(frames)

    def close(self) -> None:
        """Stop the worker and remove its ring (idempotent)."""
        if self._reader is not None:
            self._reader.close()
            self._reader = None
        self._sup.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
