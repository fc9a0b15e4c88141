"""``WS /ws/camera``: a browser sends its webcam as JPEG frames, the server estimates the pose and
answers with angle frames on the same socket (the fallback for devices too weak to run MediaPipe).

docs/protocol.md "Browser camera" is the reference for clients. Per connection:

- Admission: at most ``settings.max_camera_streams`` connections hold a camera slot at once (each
  costs most of a CPU core). The next is accepted, told why in an ``error`` and closed with 1013,
  so that a browser can show the reason (a refused handshake reaches a page as a bare 1006). A
  slot is held until the connection's estimator is closed.
- One estimator (MediaPipe by default, built after the hello, ~0.5 s) in one dedicated thread:
  the event loop never waits for it. Latest wins: a frame that arrives while the estimator is
  busy replaces the one waiting (counted in ``dropped``), so an admitted stream is never slowed
  by a backlog and the others never by it.
- The result goes through the stream (``LiveStream.process``) like any other: the browser gets
  the encoded angle frames as a subscriber of its own stream, viewers on ``/ws/streams/{id}``.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import logging
import time
from collections.abc import Callable
from typing import Any

import cv2
import numpy as np
from fastapi import WebSocket

from service.capture.estimators.base import Estimator
from service.capture.push import check_jpeg
from service.frames import ImageFrame, RotationFrame
from service.server.access import Access
from service.server.broadcast import CLOSE_TRY_AGAIN
from service.server.ingest.decoders import FrameError, read_time, unpack_map
from service.server.ingest.hello import HelloError, parse_camera_hello
from service.server.ingest.link import (
    CLOSE_SERVER_ERROR,
    IngestHub,
    Outcome,
    link_for,
    ready_message,
    receive_hello,
    receive_message,
    refuse,
    reject,
    run_link,
    stream_extractor,
)
from service.server.live import LiveStream

__all__ = ["CameraDecoder", "serve_camera"]

log = logging.getLogger("jointangles.camera")

EstimatorFactory = Callable[[], Estimator]


def _mediapipe() -> Estimator:
    from service.capture.estimators.mediapipe import MediaPipePoseEstimator

    return MediaPipePoseEstimator()


class CameraDecoder:
    """Cheap checks of one camera message ``{"t": seconds, "jpeg": bin}`` (decoding comes later)."""

    def __init__(self, max_bytes: int) -> None:
        self.max_bytes = max_bytes
        self.last_t = float("-inf")

    def decode(self, message: bytes | str) -> tuple[bytes, float]:
        doc = unpack_map(message, ("t", "jpeg"))
        t = read_time(doc["t"], self.last_t)
        reason = check_jpeg(doc["jpeg"], self.max_bytes)
        if reason:
            raise FrameError(f"jpeg: {reason}")
        self.last_t = t
        return bytes(doc["jpeg"]), t


class _Worker:
    """The connection's estimator in its own thread; ``run`` is called there only."""

    def __init__(self, factory: EstimatorFactory) -> None:
        self.factory = factory
        self.estimator: Estimator | None = None
        self.executor = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="camera")

    def build(self) -> None:
        self.estimator = self.factory()

    def run(self, jpeg: bytes, t: float, index: int) -> tuple[RotationFrame, float] | str:
        raw = cv2.imdecode(np.frombuffer(jpeg, dtype=np.uint8), cv2.IMREAD_COLOR)
        if raw is None:
            return f"jpeg: {len(jpeg)} bytes do not decode as an image"
        assert self.estimator is not None
        start = time.perf_counter()
        frame = self.estimator.estimate(ImageFrame(image=np.asarray(raw, dtype=np.uint8), t=t, index=index))
        return frame, time.perf_counter() - start

    def close(self) -> None:
        if self.estimator is not None:
            self.estimator.close()

    async def call(self, fn: Callable[..., Any], *args: Any) -> Any:
        return await asyncio.get_running_loop().run_in_executor(self.executor, fn, *args)

    def shut(self, done: Callable[[], None]) -> None:
        """Close the estimator after any estimate in progress, then call ``done`` (in the loop)."""
        loop = asyncio.get_running_loop()

        def closed(_: object) -> None:
            with contextlib.suppress(RuntimeError):  # the loop is gone: the service is stopping
                loop.call_soon_threadsafe(done)

        future = self.executor.submit(self.close)
        future.add_done_callback(closed)
        self.executor.shutdown(wait=False)


async def serve_camera(hub: IngestHub, websocket: WebSocket, ticket: str | None,
                       factory: EstimatorFactory | None = None) -> None:
    """``WS /ws/camera`` (see module docstring)."""
    access = await hub.authorize(websocket, ticket, "camera")
    if access is None:
        return
    await websocket.accept()
    cap = hub.max_camera_streams
    if hub.camera_active >= cap:
        await refuse(websocket, CLOSE_TRY_AGAIN,
                     f"camera streams are at capacity ({cap}); try again later" if cap else
                     "the browser camera is disabled on this server (max_camera_streams = 0)")
        return
    hub.camera_active += 1  # held until the estimator is closed (see _Worker.shut)
    worker = _Worker(factory or _mediapipe)

    def release() -> None:
        hub.camera_active -= 1

    try:
        await _serve(hub, websocket, access, worker)
    finally:
        worker.shut(release)


async def _serve(hub: IngestHub, websocket: WebSocket, access: Access, worker: _Worker) -> None:
    cfg, rt = hub.config, hub.runtime
    try:
        text = await receive_hello(websocket, cfg, cfg.max_camera_bytes)
        if text is None:
            return
        name, table = parse_camera_hello(text)
    except HelloError as exc:
        await refuse(websocket, exc.code, str(exc))
        return
    try:
        await worker.call(worker.build)
    except Exception as exc:
        log.exception("camera: the estimator could not be built")
        await refuse(websocket, CLOSE_SERVER_ERROR, f"the camera estimator could not start: {exc}")
        return
    assert worker.estimator is not None
    info = worker.estimator.info
    try:
        stream_id = hub.claim(name, "camera")  # no await from here to register: nobody else claims it
    except HelloError as exc:
        await refuse(websocket, exc.code, str(exc))
        return
    stream = LiveStream(stream_id, None, extractor=stream_extractor(rt, table.id))
    link = link_for("camera", stream_id, access)
    decoder = CameraDecoder(cfg.max_camera_bytes)
    sub = stream.broadcaster.subscribe("msgpack")
    pending: list[tuple[int, bytes, float]] = []  # at most one: the newest frame not yet estimated
    wake = asyncio.Event()
    hub.register(link, stream)
    log.info("camera %s (table %s) opened by %s", stream_id, table.id, access.actor)

    async def receive_loop() -> Outcome:
        while True:
            message = await receive_message(websocket, cfg.max_camera_bytes)
            if message is None or isinstance(message, tuple):
                return message
            seq = link.received
            link.received += 1
            try:
                jpeg, t = decoder.decode(message)
            except FrameError as exc:
                reject(link, sub, seq, str(exc))
                continue
            link.accepted += 1
            if pending:
                link.dropped += 1
                pending.clear()
            pending.append((seq, jpeg, t))
            wake.set()

    async def estimate_loop() -> None:
        index = 0
        while True:
            await wake.wait()
            wake.clear()
            if not pending:
                continue
            seq, jpeg, t = pending.pop()
            start = time.perf_counter()
            try:
                result = await worker.call(worker.run, jpeg, t, index)
            except Exception:  # the estimator's fault, not the frame's: say so, keep the stream
                log.exception("camera %s: the estimator failed on frame %d", stream_id, seq)
                result = "the estimator failed on this frame"
            if isinstance(result, str):
                reject(link, sub, seq, result)
                continue
            frame, seconds = result
            index += 1
            link.processed += 1
            link.estimate_s.append(seconds)
            stream.process(frame)
            link.handle_s.append(time.perf_counter() - start)
            if pending:
                wake.set()

    try:
        await websocket.send_text(ready_message("camera", stream, info, table, cfg.max_camera_bytes,
                                                cfg.ack_interval_s))
        await run_link(websocket, link, sub, stream.broadcaster, receive_loop, cfg.ack_interval_s,
                       background=(estimate_loop,))
    except Exception:
        log.debug("camera %s ended with an exception", stream_id, exc_info=True)
    finally:
        stream.broadcaster.unsubscribe(sub)
        hub.unregister(link, stream)
        log.info("camera %s closed: %d frames, %d estimated, %d dropped, %d rejected", stream_id,
                 link.accepted, link.processed, link.dropped, link.rejected)
