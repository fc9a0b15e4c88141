"""The capture/inference worker: source -> estimator -> ring buffer, in its own process.

``run_worker`` is the child process's entry point (``WorkerSupervisor`` starts it with the spawn
method and restarts it when it dies). It builds a *producer* from its ``WorkerConfig``:

- an ``ImagePipeline``: a frame source read on a thread that keeps only the newest frame
  (``LatestFrameGrabber``: when the estimator is slower than the camera, older frames are
  dropped and counted, so latency cannot build up), then the estimator on the worker's main
  thread; files are paced at their media rate like a camera. An unpaced file is read on
  demand instead (no thread, nothing dropped): every frame, as fast as the estimator goes;
- or a ``ReplayProducer`` of a recorded rotation stream,

and writes every ``RotationFrame`` it produces into the shared-memory ring. Every
``report_every`` seconds it sends a ``WorkerReport`` (counts, timings, source health) to the
supervisor through a queue, without ever blocking on it.

Preview (``WorkerConfig.preview``, off by default): after the ring write, the image just
estimated is offered to a ``PreviewPublisher`` (service/shm/preview.py), which publishes a
downscaled JPEG of it, at most 15 a second, into the supervisor's preview slot; and the frames'
``StreamInfo`` carries the images' size, so that clients can place the image keypoints.

Timings (``perf_counter``): ``estimate`` is the estimator call; ``model`` the part of it spent
inside the model, when the estimator reports it (``last_model_s``); ``overhead`` is everything
the worker spends on a frame beyond the model, from taking the decoded frame to the end of the
ring write (colour conversion, the landmark rig, packing, the write).
"""

from __future__ import annotations

import contextlib
import os
import queue
import signal
import threading
import time
import traceback
from collections import deque
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np

from service.assets import DEMO_CLIP
from service.capture.estimators import DEFAULT_ESTIMATOR, create_estimator
from service.capture.estimators.base import Estimator
from service.capture.grabber import GrabberState, LatestFrameGrabber
from service.capture.push import PushChannel, PushSource
from service.capture.replay import ReplayProducer
from service.capture.sources import FrameSource, SourceHealth, SourceState, open_source
from service.frames import ImageFrame, RotationFrame, StreamInfo
from service.shm.preview import PreviewPublisher, PreviewWriter
from service.shm.ring_buffer import RingWriter

__all__ = ["DEMO_CLIP", "ImagePipeline", "WorkerConfig", "WorkerReport", "build_producer", "run_worker"]

EXIT_FATAL = 3  # the worker could not build its producer (bad config, model missing)


@dataclass(frozen=True, slots=True)
class WorkerConfig:
    """What one worker runs. Picklable: it crosses the process boundary.

    ``source``: ``"demo"`` (the bundled clip), a camera index or ``/dev/video*`` path, a file
    path, an ``rtsp://``/``http://`` URL, ``"push"`` (JPEG frames pushed by the service, e.g. a
    browser webcam) or ``"replay:PATH.npz"`` (a recorded rotation stream; ``estimator`` unused).
    ``loop``/``pace`` apply to files (``pace``: release frames at the media rate, as a camera
    would); ``replay_speed`` to replays (0: as fast as possible); ``table`` overrides a replay's
    table. ``preview``: publish a downscaled JPEG of the estimated images into the preview slot
    the supervisor gives the worker (never for replays: they have no images).
    """

    source: str = "demo"
    estimator: str = DEFAULT_ESTIMATOR
    loop: bool = True
    pace: bool = True
    replay_speed: float = 1.0
    table: str | None = None
    report_every: float = 0.5
    preview: bool = False

    def describe(self) -> str:
        if self.source.startswith("replay:"):
            return f"replay {self.source[7:]} at {self.replay_speed}x"
        return f"{self.source} -> {self.estimator}"


@dataclass(frozen=True, slots=True)
class WorkerReport:
    """A worker's periodic health report (times in milliseconds over the last 300 frames)."""

    pid: int
    at: float  # monotonic time of the report
    stream: StreamInfo | None
    source: SourceHealth | None
    frames_in: int = 0  # frames the source delivered
    frames_out: int = 0  # frames written to the ring
    dropped: int = 0  # frames skipped because the estimator was busy (newest-frame policy)
    valid_out: int = 0  # frames with a pose
    estimate_ms: tuple[float, float] | None = None  # (p50, p99)
    model_ms: tuple[float, float] | None = None
    overhead_ms: tuple[float, float] | None = None
    fps_out: float = 0.0  # over the last report interval
    finished: bool = False  # the source ended (a file without loop, a replay's end)
    error: str = ""  # a fatal error: the worker stops after reporting it


class Producer(Protocol):
    """What the worker loop pulls ``RotationFrame``s from."""

    info: StreamInfo

    def next(self, timeout: float | None = None) -> RotationFrame | None: ...

    def close(self) -> None: ...


class ImagePipeline:
    """Newest frame of ``source`` -> ``estimator`` (see module docstring).

    ``last_image`` is the image of the frame ``next`` returned last. ``image_size``: stamp each
    frame's ``StreamInfo`` with the size of its image (``StreamInfo.image_size``).
    """

    def __init__(self, source: FrameSource, estimator: Estimator, *, pace: bool,
                 image_size: bool = False) -> None:
        self.source = source
        self.estimator = estimator
        self.info = estimator.info
        on_demand = not source.live and not pace
        self.grabber = None if on_demand else LatestFrameGrabber(source, pace=pace)
        self.last_estimate_s = 0.0
        self.last_model_s: float | None = None
        self.last_image: ImageFrame | None = None
        self.image_size = image_size
        self._sized: tuple[StreamInfo, StreamInfo] | None = None  # (estimator's, with the size)

    @property
    def finished(self) -> bool:
        if self.grabber is None:
            return self.source.health().state in (SourceState.ENDED, SourceState.CLOSED)
        return self.grabber.state is not GrabberState.RUNNING

    @property
    def frames_in(self) -> int:
        return self.source.health().frames_read if self.grabber is None else self.grabber.frames_in

    @property
    def dropped(self) -> int:
        return 0 if self.grabber is None else self.grabber.dropped

    def next(self, timeout: float | None = None) -> RotationFrame | None:
        image = self.source.read(timeout) if self.grabber is None else self.grabber.get(timeout)
        if image is None:
            return None
        t0 = time.perf_counter()
        frame = self.estimator.estimate(image)
        self.last_estimate_s = time.perf_counter() - t0
        self.last_model_s = getattr(self.estimator, "last_model_s", None)
        self.last_image = image
        return self._with_size(frame, image) if self.image_size else frame

    def _with_size(self, frame: RotationFrame, image: ImageFrame) -> RotationFrame:
        """``frame`` with its image's size in its info (one info object per size, so the ring
        publishes a new stream only when the size changes)."""
        h, w = image.image.shape[:2]
        size = (int(w), int(h))
        if frame.info.image_size == size:
            return frame
        sized = self._sized
        if sized is None or sized[0] is not frame.info or sized[1].image_size != size:
            sized = self._sized = (frame.info, replace(frame.info, image_size=size))
        return replace(frame, info=sized[1])

    def close(self) -> None:
        if self.grabber is not None:
            self.grabber.stop()
        self.source.close()
        self.estimator.close()


def build_producer(config: WorkerConfig, push: PushChannel | None = None) -> ImagePipeline | ReplayProducer:
    """The producer ``config`` describes; raises with a reason when it cannot be built."""
    if config.source.startswith("replay:"):
        return ReplayProducer(config.source[len("replay:"):], speed=config.replay_speed,
                              loop=config.loop, table=config.table)
    source: FrameSource
    if config.source == "push":
        if push is None:
            raise ValueError("source 'push' needs the service's PushChannel")
        source = PushSource(push)
    elif config.source == "demo":
        source = open_source(str(DEMO_CLIP), loop=config.loop)
    else:
        source = open_source(config.source, loop=config.loop)
    try:
        estimator = create_estimator(config.estimator)
    except BaseException:
        source.close()
        raise
    return ImagePipeline(source, estimator, pace=config.pace, image_size=config.preview)


@dataclass
class _Stats:
    """Counters and recent timings kept by the worker loop."""

    frames_out: int = 0
    valid_out: int = 0
    estimate: deque[float] = field(default_factory=lambda: deque(maxlen=300))
    model: deque[float] = field(default_factory=lambda: deque(maxlen=300))
    overhead: deque[float] = field(default_factory=lambda: deque(maxlen=300))
    window_start: float = field(default_factory=time.monotonic)
    window_frames: int = 0


def _p50_p99(values: deque[float]) -> tuple[float, float] | None:
    if not values:
        return None
    a = np.fromiter(values, dtype=np.float64) * 1e3
    return float(np.percentile(a, 50)), float(np.percentile(a, 99))


def _report(producer: Producer | None, stats: _Stats, *, finished: bool = False, error: str = ""
            ) -> WorkerReport:
    now = time.monotonic()
    span = max(now - stats.window_start, 1e-9)
    fps = stats.window_frames / span
    stats.window_start, stats.window_frames = now, 0
    source = frames_in = dropped = None
    if isinstance(producer, ImagePipeline):
        source = producer.source.health()
        frames_in, dropped = producer.frames_in, producer.dropped
    return WorkerReport(
        pid=os.getpid(), at=now, stream=None if producer is None else producer.info, source=source,
        frames_in=stats.frames_out if frames_in is None else frames_in, frames_out=stats.frames_out,
        dropped=dropped or 0, valid_out=stats.valid_out, estimate_ms=_p50_p99(stats.estimate),
        model_ms=_p50_p99(stats.model), overhead_ms=_p50_p99(stats.overhead), fps_out=fps,
        finished=finished, error=error)


def _send(reports: Any, report: WorkerReport) -> None:
    with contextlib.suppress(queue.Full):  # the supervisor is behind; it wants the newest anyway
        reports.put_nowait(report)


def run_worker(config: WorkerConfig, ring_name: str, stop: Any, reports: Any,
               push: PushChannel | None = None, preview: str | None = None) -> None:
    """Child-process entry point: run until ``stop`` (an Event) is set or the source ends.

    ``preview``: the name of the supervisor's preview slot, when ``config.preview`` is set.
    Exits with ``EXIT_FATAL`` after reporting the reason when the producer cannot be built.
    SIGTERM is handled as a stop request.
    """
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the service's Ctrl-C is the supervisor's to handle
    stats = _Stats()
    try:
        producer = build_producer(config, push)
    except Exception as exc:  # reported to the supervisor, which restarts us with backoff
        _send(reports, _report(None, stats, error=f"cannot start {config.describe()}: {exc}"))
        _flush(reports)
        os._exit(EXIT_FATAL)
    writer = RingWriter.attach(ring_name)
    publisher = None
    try:
        if config.preview and preview is not None and isinstance(producer, ImagePipeline):
            publisher = PreviewPublisher(PreviewWriter.attach(preview))
        writer.set_stream(producer.info)
        _loop(producer, writer, stats, stop, reports, config.report_every, publisher)
    except Exception:
        _send(reports, _report(producer, stats, error=traceback.format_exc(limit=5)))
        _flush(reports)
        raise
    finally:
        producer.close()
        writer.close()
        if publisher is not None:
            publisher.close()
        _flush(reports)


def _loop(producer: ImagePipeline | ReplayProducer, writer: RingWriter, stats: _Stats, stop: Any,
          reports: Any, report_every: float, preview: PreviewPublisher | None = None) -> None:
    next_report = time.monotonic() + report_every
    parent = os.getppid()
    while not stop.is_set():
        if os.getppid() != parent:  # the service was killed (SIGKILL skips our stop event): end too
            return
        frame = producer.next(timeout=0.1)
        taken = time.perf_counter()
        if frame is not None:
            writer.write(frame)
            done = time.perf_counter()
            stats.frames_out += 1
            stats.valid_out += frame.valid
            stats.window_frames += 1
            if isinstance(producer, ImagePipeline):
                est = producer.last_estimate_s
                model = producer.last_model_s
                stats.estimate.append(est)
                if model is not None:
                    stats.model.append(model)
                    stats.overhead.append(done - taken + est - model)
                if preview is not None and producer.last_image is not None:  # after the timings
                    preview.offer(producer.last_image, now=time.monotonic())
        finished = frame is None and (not isinstance(producer, ImagePipeline) or producer.finished)
        if time.monotonic() >= next_report or finished:
            _send(reports, _report(producer, stats, finished=finished))
            next_report = time.monotonic() + report_every
        if finished:
            return


def _flush(reports: Any) -> None:
    """Let the queue's feeder thread hand over what was put (a queue's own close would race)."""
    closer = threading.Thread(target=lambda: (reports.close(), reports.join_thread()), daemon=True)
    closer.start()
    closer.join(2.0)
