"""``WS /ws/camera``: a browser sends its webcam as JPEG frames, a worker process estimates the pose
and the server answers with angle frames on the same socket (the fallback for devices too weak to
run MediaPipe themselves).

docs/protocol.md "Browser camera" is the reference for clients. Per connection:

- Admission: at most ``settings.max_camera_streams`` connections hold a camera slot at once; each
  slot is one worker process (about a core and 300 MB resident). The next is accepted, told
  why in an ``error`` and closed with 1013, so that a browser can show the reason (a refused
  handshake reaches a page as a bare 1006). A slot is held until the connection's worker is gone;
  a connection that has sent no accepted frame for ``CAMERA_IDLE_S`` (10 s; counted from
  ``ready``) is closed with 1013 and the reason, and its slot given back.
- A JPEG is checked from its header before it is queued (``check_jpeg``: size, markers, and the
  declared width x height at most ``settings.max_camera_pixels``, 1920 x 1080 either way): a
  decompression bomb (a few KB declaring 8192 x 8192) gets an ``error`` with its ``seq`` and is
  never decoded; the worker checks again, with the same limit, before it decodes.
- The web process never builds an estimator: after the hello the connection starts its own
  ``PushWorker`` (service/capture/supervisor.py: a ``"push"`` worker with its own ring, named
  ``<instance>-cam<n>``), ~2.5 s while MediaPipe loads, then answers ``ready``.
- One frame in flight: the newest JPEG is pushed when the worker has returned the previous
  one. Latest wins: a frame that arrives meanwhile replaces the one waiting (counted in
  ``dropped``), so an admitted stream is never slowed by a backlog and the others never by it.
- The worker's result is read back from its ring and goes through the stream
  (``LiveStream.process``) like any other: the browser gets the encoded angle frames as a
  subscriber of its own stream, viewers on ``/ws/streams/{id}``. A frame the worker cannot
  decode gets an ``error`` with its ``seq``. A worker that dies is restarted (the frame in
  flight gets an ``error``, frames meanwhile wait, latest wins); after ``MAX_RESTARTS`` deaths
  in one connection, or a restart that does not come back, the connection is closed with 1011
  and the reason.
- The connection follows its grant, as an ingest connection does (``link.run_link``): a revoked
  key or an expired or revoked invite closes it within a second, with an ``error`` and 1008.
"""

from __future__ import annotations

import asyncio
import itertools
import logging
import time

from fastapi import APIRouter, WebSocket

from service.capture.supervisor import (
    MAX_PIXELS,
    PushWorker,
    PushWorkerError,
    check_jpeg,
    push_instance,
    sweep_push_rings,
)
from service.frames import RotationFrame, StreamInfo
from service.server.access import Access
from service.server.broadcast import CLOSE_TRY_AGAIN
from service.server.ingest.decoders import FrameError, read_time, unpack_map
from service.server.ingest.hello import HelloError, parse_camera_hello
from service.server.ingest.link import (
    CLOSE_SERVER_ERROR,
    HubDep,
    IngestHub,
    Link,
    Outcome,
    delivered,
    finish,
    is_finish,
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

__all__ = ["CAMERA_ESTIMATOR", "CAMERA_IDLE_S", "MAX_RESTARTS", "CameraDecoder", "router", "serve_camera"]

log = logging.getLogger("jointangles.camera")

#: What camera workers run: the browser camera's stream is the landmark rig's.
CAMERA_ESTIMATOR = "mediapipe"
#: Worker deaths one connection survives (each restart costs the model's start-up, ~2.5 s).
MAX_RESTARTS = 3
RESTART_TIMEOUT_S = 30.0  # a restarted worker that is not running by then ends the connection
START_TIMEOUT_S = 60.0
#: An admitted camera with no accepted frame for this long is closed (1013) and its slot released.
CAMERA_IDLE_S = 10.0
POLL_S = 0.002  # how often the ring is read while a frame is in flight

router = APIRouter()

_workers = itertools.count(1)
_swept: set[str] = set()  # instances whose crashed predecessors' rings this process removed


class CameraDecoder:
    """Cheap checks of one camera message ``{"t": seconds, "jpeg": bin}`` (decoding comes later)."""

    def __init__(self, max_bytes: int, max_pixels: int = MAX_PIXELS) -> None:
        self.max_bytes = max_bytes
        self.max_pixels = max_pixels
        self.last_t = float("-inf")

    def decode(self, message: bytes | str) -> tuple[bytes, float]:
        doc = unpack_map(message, ("t", "jpeg"))
        t = read_time(doc["t"], self.last_t)
        reason = check_jpeg(doc["jpeg"], self.max_bytes, self.max_pixels)
        if reason:
            raise FrameError(f"jpeg: {reason}")
        self.last_t = t
        return bytes(doc["jpeg"]), t


def _new_worker(base: str, estimator: str, max_pixels: int) -> tuple[PushWorker, StreamInfo]:
    """A started worker and its stream info (blocking: run it in a thread)."""
    if base not in _swept:
        _swept.add(base)
        removed = sweep_push_rings(base)
        if removed:
            log.warning("camera: removed rings left by a crashed service: %s", ", ".join(removed))
    worker = PushWorker(push_instance(base, next(_workers)), estimator=estimator, max_pixels=max_pixels)
    try:
        return worker, worker.start(START_TIMEOUT_S)
    except BaseException:
        worker.close()
        raise


@router.websocket("/ws/camera")
async def ws_camera(websocket: WebSocket, hub: HubDep, ticket: str | None = None) -> None:
    await serve_camera(hub, websocket, ticket)


async def serve_camera(hub: IngestHub, websocket: WebSocket, ticket: str | None,
                       estimator: str | None = None) -> None:
    """``WS /ws/camera`` (see module docstring); ``estimator``: the workers' estimator spec."""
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
    hub.camera_active += 1  # held until the worker is gone (see _release)
    worker: list[PushWorker] = []
    try:
        await _serve(hub, websocket, access, estimator or CAMERA_ESTIMATOR, worker)
    finally:
        _release(hub, worker[0] if worker else None)


def _release(hub: IngestHub, worker: PushWorker | None) -> None:
    """Stop the worker in a thread, then give the slot back (in the loop)."""
    if worker is None:
        hub.camera_active -= 1
        return
    loop = asyncio.get_running_loop()

    def done(_: object) -> None:
        hub.camera_active -= 1

    loop.run_in_executor(None, worker.close).add_done_callback(done)


async def _serve(hub: IngestHub, websocket: WebSocket, access: Access, estimator: str,
                 holder: list[PushWorker]) -> None:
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
        worker, info = await asyncio.to_thread(_new_worker, rt.settings.instance, estimator,
                                               rt.settings.max_camera_pixels)
    except (PushWorkerError, OSError, ValueError) as exc:
        log.error("camera: the worker could not start: %s", exc)
        await refuse(websocket, CLOSE_SERVER_ERROR, f"the camera estimator could not start: {exc}")
        return
    holder.append(worker)
    try:
        stream_id = await hub.claim(name, "camera")  # no await from here to register: nobody else claims it
    except HelloError as exc:
        await refuse(websocket, exc.code, str(exc))
        return
    stream = LiveStream(stream_id, None, extractor=stream_extractor(rt, table.id))
    link = link_for("camera", stream_id, access)
    decoder = CameraDecoder(cfg.max_camera_bytes, rt.settings.max_camera_pixels)
    sub = stream.broadcaster.subscribe("msgpack")
    pending: list[tuple[int, bytes, float]] = []  # at most one: the newest frame not yet pushed
    wake = asyncio.Event()
    hub.register(link, stream)
    log.info("camera %s (table %s) opened by %s, worker ring %s", stream_id, table.id, access.actor,
             worker.ring_name)

    async def receive_loop() -> Outcome:
        last_frame = time.monotonic()
        while True:
            left = last_frame + CAMERA_IDLE_S - time.monotonic()
            try:
                message = await asyncio.wait_for(receive_message(websocket, cfg.max_camera_bytes),
                                                 max(0.0, left))
            except TimeoutError:
                log.info("camera %s: no frame for %g s, closing to release its slot", stream_id,
                         CAMERA_IDLE_S)
                return (CLOSE_TRY_AGAIN, f"no frame for {CAMERA_IDLE_S:g} s: the camera slot is released; "
                                         "reconnect to send frames again")
            if message is None or isinstance(message, tuple):
                return message
            seq = link.received
            link.received += 1
            if isinstance(message, str) and is_finish(message):  # the patient's "Finish" button
                refused = finish(rt, link)
                if refused is None:
                    return (1000, "session finished")
                await delivered(sub, reject(link, sub, seq, refused))
                continue
            try:
                jpeg, t = decoder.decode(message)
            except FrameError as exc:  # answered before the next message: a burst loses no error
                await delivered(sub, reject(link, sub, seq, str(exc)))
                continue
            link.accepted += 1
            last_frame = time.monotonic()
            if pending:
                link.dropped += 1
                pending.clear()
            pending.append((seq, jpeg, t))
            wake.set()

    async def estimate_loop() -> None:
        inflight: tuple[int, float, float] | None = None  # (seq, t, when pushed)
        down_since: float | None = None
        while True:
            if inflight is None and pending and worker.ready:
                seq, jpeg, t = pending.pop()
                try:
                    worker.submit(jpeg, t)
                except ValueError as exc:
                    reject(link, sub, seq, str(exc))
                    continue
                inflight = (seq, t, time.perf_counter())
            if inflight is not None:
                result = worker.poll()
                done = [f for f in result.frames if f.t == inflight[1]]
                if done:
                    _processed(worker, link, stream, done[0], inflight[2])
                    inflight = None
                elif result.failed:
                    reject(link, sub, inflight[0], result.failed)
                    inflight = None
                await asyncio.sleep(POLL_S)
                continue
            if not worker.ready:
                now = time.monotonic()
                down_since = down_since or now
                health = worker.health()
                if health.restarts > MAX_RESTARTS or now - down_since > RESTART_TIMEOUT_S:
                    await _close(websocket, f"the camera's estimator process failed "
                                                 f"{health.restarts} times: {health.last_error}")
                    return
                await asyncio.sleep(0.05)
                continue
            down_since = None
            if not pending:
                wake.clear()
                await wake.wait()

    try:
        await websocket.send_text(ready_message("camera", stream, info, table, cfg.max_camera_bytes,
                                                cfg.ack_interval_s))
        await run_link(websocket, link, sub, stream.broadcaster, receive_loop, cfg.ack_interval_s,
                       background=(estimate_loop,), hub=hub)
    except Exception:
        log.debug("camera %s ended with an exception", stream_id, exc_info=True)
    finally:
        stream.broadcaster.unsubscribe(sub)
        hub.unregister(link, stream)
        log.info("camera %s closed: %d frames, %d estimated, %d dropped, %d rejected, %d worker restarts",
                 stream_id, link.accepted, link.processed, link.dropped, link.rejected, worker.restarts)


def _processed(worker: PushWorker, link: Link, stream: LiveStream, frame: RotationFrame,
               pushed: float) -> None:
    """Count and publish the worker's frame; ``handle_s`` is push -> published, the worker's
    report gives ``estimate_s`` (its median estimate time)."""
    link.processed += 1
    stream.process(frame)
    link.handle_s.append(time.perf_counter() - pushed)
    report = worker.health().report
    if report is not None and report.estimate_ms is not None:
        link.estimate_s.append(report.estimate_ms[0] / 1e3)


async def _close(websocket: WebSocket, reason: str) -> None:
    """End the connection from the server's side: an ``error`` (seq null), then 1011."""
    log.error("camera: closing: %s", reason)
    await refuse(websocket, CLOSE_SERVER_ERROR, reason)
