"""The FastAPI application: live angle streams over WebSocket, sessions, health, metrics, REST.

``create_app(settings=..., store=..., source=...)`` builds it with keyword-only dependencies;
API keys are the store's unless ``keys`` is given. The lifespan handler marks sessions a dead
server left recording as interrupted, starts the supervised capture worker for ``source`` and
the stream's pump task; on shutdown it ends recordings, then stops the pump, the worker and the
ring. docs/protocol.md describes the wire protocol.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
from collections.abc import AsyncIterator
from dataclasses import dataclass, field, replace
from typing import Annotated, Any

import numpy as np
from fastapi import FastAPI, HTTPException, Request, WebSocket, WebSocketDisconnect
from fastapi.responses import JSONResponse, PlainTextResponse
from pydantic import BaseModel

from service.capture.supervisor import WorkerSupervisor
from service.capture.worker import WorkerConfig
from service.server.access import (
    Access,
    KeyVerifier,
    Role,
    TicketBook,
    access_from,
    allowed,
    origin_allowed,
    requires,
)
from service.server.broadcast import CLOSE_TRY_AGAIN, Broadcaster
from service.server.ingest.ingest import add_ingest_routes
from service.server.live import LiveStream, StreamExtractor
from service.server.pages import add_page_routes
from service.server.preview import add_preview_routes
from service.server.protocol import Format
from service.server.sessions.routes import (
    ActiveRecording,
    add_session_routes,
    invite_stream_ended,
    invite_stream_started,
    may_watch_session,
    stop_all_recordings,
    watched_session,
)
from service.server.settings import Settings
from service.store import (
    InviteScope,
    NotFoundError,
    SessionStateError,
    Store,
    StoreUnavailableError,
    recover_interrupted,
)

__all__ = ["LIVE_STREAM", "create_app"]

log = logging.getLogger("jointangles")
LIVE_STREAM = "live"  # the id of the service's own source


@dataclass
class Runtime:
    """What the lifespan starts; on ``app.state.runtime``."""

    settings: Settings
    source: WorkerConfig
    store: Store
    keys: KeyVerifier
    tickets: TicketBook = field(default_factory=TicketBook)
    recordings: dict[str, ActiveRecording] = field(default_factory=dict)
    supervisor: WorkerSupervisor | None = None
    streams: dict[str, LiveStream] = field(default_factory=dict)
    tasks: list[asyncio.Task[Any]] = field(default_factory=list)


class TicketRequest(BaseModel):
    path: str


class TicketResponse(BaseModel):
    ticket: str
    path: str
    expires_in_s: float


class StoreKeys:
    """API keys as the store holds them (salted hashes); the audit actor is the key's id."""

    def __init__(self, store: Store) -> None:
        self.store = store

    def verify_key(self, key: str) -> Role | None:
        record = self.store.verify_api_key(key)
        return None if record is None else record.role.value


def create_app(*, settings: Settings, store: Store, source: WorkerConfig,
               keys: KeyVerifier | None = None) -> FastAPI:
    """The service (see module docstring)."""
    source = replace(source, preview=settings.preview)  # the setting decides, nothing else
    runtime = Runtime(settings=settings, source=source, store=store, keys=keys or StoreKeys(store))

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        await _start(runtime)
        try:
            yield
        finally:
            await _stop(runtime)

    app = FastAPI(title="jointangles", version="0.1.0", lifespan=lifespan,
                  description="Clinical joint angles from one live camera (see docs/protocol.md).")
    app.state.runtime = runtime
    _error_handlers(app)
    _routes(app, runtime)
    add_preview_routes(app, runtime)
    add_session_routes(app, runtime, store)
    add_page_routes(app)

    async def authorize(websocket: WebSocket, ticket: str | None, action: str) -> Access | None:
        return await _ws_access(runtime, websocket, ticket, action)

    hub = add_ingest_routes(app, runtime, authorize=authorize)
    hub.on_register = lambda link, stream: invite_stream_started(runtime, store, link.session, stream)
    hub.on_unregister = lambda link, stream: invite_stream_ended(runtime, store, link.session)
    return app


async def _start(rt: Runtime) -> None:
    if rt.settings.no_auth:
        log.warning("*** --no-auth: NO API KEYS ARE CHECKED. Development only; bound to %s. ***",
                    rt.settings.host)
    interrupted = await asyncio.to_thread(recover_interrupted, rt.store)
    if interrupted:
        log.warning("sessions left recording by a stopped server, now marked interrupted: %s",
                    ", ".join(interrupted))
    sup = await asyncio.to_thread(WorkerSupervisor, rt.source, instance=rt.settings.instance)
    rt.supervisor = sup
    await asyncio.to_thread(sup.start)
    reader = sup.reader()
    live_clock = rt.source.source not in ("demo",) and not rt.source.source.startswith("replay:") \
        and not _is_file(rt.source.source)
    stream = LiveStream(LIVE_STREAM, reader, monotonic_clock=live_clock, keypoints=rt.settings.preview,
                        extractor=StreamExtractor(filter=rt.settings.filter_spec(), table=rt.settings.table))
    rt.streams[LIVE_STREAM] = stream
    rt.tasks.append(asyncio.create_task(stream.pump(), name="pump live"))
    # Everything loaded so far (FastAPI, numpy, scipy, tables: ~120k objects) lives as long as the
    # process. Freezing it keeps full garbage collections short: unfrozen, they paused the loop
    # for up to 108 ms with 200 clients and every client lost the frames of that pause.
    gc.collect()
    gc.freeze()


def _is_file(spec: str) -> bool:
    return "://" not in spec and not spec.isdigit() and not spec.startswith("/dev/video") and spec != "push"


async def _stop(rt: Runtime) -> None:
    await stop_all_recordings(rt, reason="the server shut down while recording")
    for task in rt.tasks:
        await Broadcaster.cancel(task)
    for stream in rt.streams.values():
        if stream.reader is not None:
            stream.reader.close()
    if rt.supervisor is not None:
        await asyncio.to_thread(rt.supervisor.close)


def _error_handlers(app: FastAPI) -> None:
    """The store's errors as HTTP answers that say what was wrong (never a bare 500)."""

    @app.exception_handler(NotFoundError)
    async def not_found(_: Request, exc: NotFoundError) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=404)

    @app.exception_handler(SessionStateError)
    async def conflict(_: Request, exc: SessionStateError) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=409)

    @app.exception_handler(StoreUnavailableError)
    async def unavailable(_: Request, exc: StoreUnavailableError) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=503, headers={"Retry-After": "1"})

    @app.exception_handler(ValueError)
    async def invalid(_: Request, exc: ValueError) -> JSONResponse:  # input checks of store/core
        return JSONResponse({"detail": str(exc)}, status_code=422)


# -- routes --------------------------------------------------------------------------------
def _routes(app: FastAPI, rt: Runtime) -> None:
    @app.get("/health", tags=["service"])
    def health() -> dict[str, Any]:
        """Liveness, worker and source state (no patient data)."""
        sup = rt.supervisor
        h = None if sup is None else sup.health()
        report = None if h is None else h.report
        source = None if report is None or report.source is None else report.source
        ok = h is not None and h.state.value in ("running", "ended")
        return {
            "status": "ok" if ok else "degraded",
            "worker": None if h is None else {"state": h.state.value, "restarts": h.restarts,
                                              "last_error": h.last_error, "pid": h.pid},
            "source": None if source is None else {
                "state": source.state.value, "last_error": source.last_error,
                "since_last_frame_s": source.since_last_frame},
            "streams": {sid: {"frames": s.frames_in, "clients": len(s.broadcaster.subscribers)}
                        for sid, s in rt.streams.items()},
        }

    @app.get("/metrics", response_class=PlainTextResponse, tags=["service"])
    def metrics() -> str:
        """Prometheus text format."""
        return _metrics_text(rt)

    @app.get("/api/streams", tags=["streams"])
    def streams(_: Annotated[Access, requires("read_streams")]) -> list[dict[str, Any]]:
        """What is live: id, frames so far, clients, rate, the hello of each."""
        return [{"id": sid, "frames": s.frames_in, "clients": len(s.broadcaster.subscribers),
                 "rate_hz": s.nominal_rate_hz, "ready": s.hello is not None}
                for sid, s in rt.streams.items()]

    @app.post("/api/tickets", tags=["auth"])
    def ticket(body: TicketRequest, access: Annotated[Access, requires("write_sessions")]) -> TicketResponse:
        """A single-use ticket for one WebSocket path (browsers cannot send headers there); the
        caller's role must be allowed on that path (watching: clinician/admin, and a session's
        own device for ``/ws/sessions/{id}``; ingest, camera: device/admin)."""
        action = {"/ws/ingest": "ingest", "/ws/camera": "camera"}.get(body.path, "read_streams")
        watched = watched_session(body.path)
        if not (allowed(access.role, action)
                or (watched is not None and may_watch_session(rt.store, access, watched))):
            raise HTTPException(403, f"role {access.role!r} may not open {body.path}")
        return TicketResponse(ticket=rt.tickets.issue(access, body.path), path=body.path,
                              expires_in_s=rt.tickets.ttl_s)

    @app.websocket("/ws/live")
    async def ws_live(websocket: WebSocket, format: Format = "msgpack", ticket: str | None = None) -> None:
        await _serve_stream(rt, websocket, LIVE_STREAM, format, ticket)

    @app.websocket("/ws/streams/{stream_id}")
    async def ws_stream(websocket: WebSocket, stream_id: str, format: Format = "msgpack",
                        ticket: str | None = None) -> None:
        await _serve_stream(rt, websocket, stream_id, format, ticket)

    @app.websocket("/ws/sessions/{session_id}")
    async def ws_session(websocket: WebSocket, session_id: str, format: Format = "msgpack",
                         ticket: str | None = None) -> None:
        """The frames of one recording session while it runs (a patient may use an invite)."""
        await _serve_stream(rt, websocket, None, format, ticket, session_id=session_id)


async def _ws_access(rt: Runtime, websocket: WebSocket, ticket: str | None, action: str, *,
                     session_id: str | None = None) -> Access | None:
    """Origin check, then a ticket, an invite (``?invite=``, only for ``session_id``'s own
    streams) or an API key header; closes (HTTP 403 before accept) when refused. A session's
    stream may also be watched by the device that created it (``may_watch_session``)."""
    if not origin_allowed(websocket.headers.get("origin"), rt.settings.origins):
        await websocket.close(code=1008, reason="origin not allowed")
        return None
    invite = websocket.query_params.get("invite")
    if invite:
        access = await asyncio.to_thread(_invite_access, rt, invite, action)
        watching = action == "read_streams"  # sending (ingest, camera) goes to the invite's own session
        if access is None or (watching and access.session_id != session_id):
            await websocket.close(code=1008, reason="the invite is not valid for this stream")
            return None
        return access
    access = rt.tickets.redeem(ticket, websocket.url.path) if ticket else access_from(
        rt, websocket.headers.get("authorization"), websocket.headers.get("x-api-key"))
    if access is None or not (allowed(access.role, action) or (
            action == "read_streams" and session_id is not None
            and await asyncio.to_thread(may_watch_session, rt.store, access, session_id))):
        await websocket.close(code=1008, reason="a valid ticket or API key is required")
        return None
    return access


def _invite_access(rt: Runtime, token: str, action: str) -> Access | None:
    """A patient's invite: STREAM scope to watch, INGEST scope to send camera or landmarks."""
    scope = InviteScope.STREAM if action == "read_streams" else InviteScope.INGEST
    invite = rt.store.verify_invite(token, scope=scope)
    if invite is None:
        return None
    return Access(role="device", actor=f"invite:{invite.id}", session_id=invite.session_id)


async def _serve_stream(rt: Runtime, websocket: WebSocket, stream_id: str | None, fmt: Format,
                        ticket: str | None, *, session_id: str | None = None) -> None:
    """Serve a live stream's frames; for ``session_id`` the stream that session is recording."""
    if await _ws_access(rt, websocket, ticket, "read_streams", session_id=session_id) is None:
        return
    if session_id is not None:
        active = rt.recordings.get(session_id)
        stream = None if active is None else active.stream
        missing = f"session {session_id!r} is not recording"
    else:
        stream = rt.streams.get(stream_id or "")
        missing = f"no live stream {stream_id!r}"
    if stream is None:
        await websocket.close(code=1008, reason=missing)
        return
    await websocket.accept()
    sub = stream.broadcaster.subscribe(fmt)
    if stream.hello is not None:
        sub.greet(stream.hello)

    async def send(message: bytes | str) -> None:
        if isinstance(message, bytes):
            await websocket.send_bytes(message)
        else:
            await websocket.send_text(message)

    sender = asyncio.create_task(stream.broadcaster.send_loop(sub, send))
    receiver = asyncio.create_task(_drain_client(websocket))
    try:
        done, _ = await asyncio.wait({sender, receiver}, return_when=asyncio.FIRST_COMPLETED)
        if sender in done and (sub.closed_reason or sub.ended):
            code, why = (CLOSE_TRY_AGAIN, sub.closed_reason) if sub.closed_reason else (1001, sub.ended)
            stream.broadcaster.unsubscribe(sub)
            # a client that stopped reading cannot take the close frame either: do not wait on it
            with contextlib.suppress(Exception):
                await asyncio.wait_for(websocket.close(code=code, reason=why[:120]), timeout=1.0)
    finally:
        stream.broadcaster.unsubscribe(sub)
        await Broadcaster.cancel(sender)
        await Broadcaster.cancel(receiver)


async def _drain_client(websocket: WebSocket) -> None:
    """Read (and ignore) what a viewer sends, so its close is noticed."""
    with contextlib.suppress(WebSocketDisconnect):
        while True:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                return


def _metrics_text(rt: Runtime) -> str:
    lines: list[str] = []

    def metric(name: str, kind: str, help_: str, samples: list[tuple[str, float]]) -> None:
        lines.append(f"# HELP jointangles_{name} {help_}")
        lines.append(f"# TYPE jointangles_{name} {kind}")
        lines.extend(f"jointangles_{name}{labels} {value:g}" for labels, value in samples)

    h = None if rt.supervisor is None else rt.supervisor.health()
    r = None if h is None else h.report
    metric("worker_frames_in_total", "counter", "Frames the source delivered to the worker.",
           [("", r.frames_in if r else 0)])
    metric("worker_frames_out_total", "counter", "Frames the worker wrote to the ring.",
           [("", r.frames_out if r else 0)])
    metric("worker_frames_dropped_total", "counter", "Frames skipped by the newest-frame policy.",
           [("", r.dropped if r else 0)])
    metric("worker_restarts_total", "counter", "Worker restarts.", [("", h.restarts if h else 0)])
    est = r.estimate_ms if r and r.estimate_ms else (float("nan"), float("nan"))
    metric("estimator_ms", "gauge", "Estimator time per frame over the last 300 frames.",
           [('{quantile="0.5"}', est[0]), ('{quantile="0.99"}', est[1])])
    for sid, s in rt.streams.items():
        lab = f'{{stream="{sid}"}}'
        proc = np.asarray(s.process_s) * 1e3 if s.process_s else np.array([np.nan])
        metric("stream_frames_total", "counter", "Angle frames produced.", [(lab, s.frames_in)])
        metric("stream_ring_missed_total", "counter", "Frames overwritten before the stream read them.",
               [(lab, s.missed)])
        metric("stream_processing_ms", "gauge", "Extraction + encoding per frame (last 600).",
               [(f'{{stream="{sid}",quantile="0.5"}}', float(np.percentile(proc, 50))),
                (f'{{stream="{sid}",quantile="0.99"}}', float(np.percentile(proc, 99)))])
        metric("stream_clients", "gauge", "Connected WebSocket clients.",
               [(lab, len(s.broadcaster.subscribers))])
        drops = sum(sub.stats.dropped for sub in s.broadcaster.subscribers)
        metric("stream_send_drops", "gauge", "Frames dropped for the connected clients (latest wins).",
               [(lab, drops)])
        depth = max((len(sub.queue) for sub in s.broadcaster.subscribers), default=0)
        metric("stream_queue_depth_max", "gauge", "Deepest client queue.", [(lab, depth)])
        metric("stream_clients_closed_slow_total", "counter", "Clients closed with 1013.",
               [(lab, s.broadcaster.closed_slow)])
    return "\n".join(lines) + "\n"
