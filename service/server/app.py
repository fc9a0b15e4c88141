"""The FastAPI application, assembled: its routers, the lifespan and the error handlers.

``create_app(settings=..., store=..., source=...)`` builds it with keyword-only dependencies;
API keys are the store's unless ``keys`` is given. The routes live in their own modules and reach
the ``Runtime`` through ``Depends(get_runtime)`` (service/server/runtime.py). The lifespan marks
sessions a dead server left recording as interrupted, starts the supervised capture worker for
``source`` and the stream's pump task (neither with ``--source none``: an API-only replica); on
shutdown it ends recordings, then stops the pump, the worker and the ring. docs/protocol.md
describes the wire protocol.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import time
from collections.abc import AsyncIterator
from dataclasses import replace
from functools import partial

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse

from service.capture.supervisor import WorkerConfig, WorkerSupervisor
from service.server import admin, guards, health, metrics, pages, preview, streams, subjects, tickets
from service.server import report as report_info
from service.server.access import KeyVerifier
from service.server.broadcast import Broadcaster
from service.server.bus import BusUnavailableError, make_bus
from service.server.ingest import camera, ingest
from service.server.ingest.link import IngestHub
from service.server.live import LiveStream, StreamExtractor
from service.server.runtime import LIVE_STREAM, Runtime, StoreKeys
from service.server.sessions import imports as session_imports
from service.server.sessions import remote as session_remote
from service.server.sessions import routes as session_routes
from service.server.sessions.recording import (
    arm_waiting_sessions,
    holder,
    invite_stream_ended,
    invite_stream_started,
    keep_leases,
    stop_all_recordings,
)
from service.server.settings import Settings
from service.source_spec import NO_SOURCE, is_live
from service.store import NotFoundError, SessionStateError, Store, StoreUnavailableError, recover_interrupted

__all__ = ["LIVE_STREAM", "create_app"]

log = logging.getLogger("jointangles")
#: The garbage collector's youngest-generation threshold once started (CPython's default: 700).
#: A round of the ingest pump holds a few thousand short-lived objects at once (its frames, their
#: angle frames, encodings), freed by reference counting when it ends: at 700 nearly every round
#: set off a collection (about 24 a second at 150 patients, 0.9 ms each, and with them full
#: collections of 50 ms), 4 % of the server's CPU; at this, none in 10 s of 150 patients.
GC_YOUNG = 10_000


def create_app(*, settings: Settings, store: Store, source: WorkerConfig,
               keys: KeyVerifier | None = None) -> FastAPI:
    """The service (see module docstring)."""
    source = replace(source, preview=settings.preview)  # the setting decides, nothing else
    bus = make_bus(settings)  # LocalBus unless --redis: then streams and tickets are replica-wide
    runtime = Runtime(settings=settings, source=source, store=store, keys=keys or StoreKeys(store),
                      tickets=bus.tickets, bus=bus)

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        await _start(runtime)
        try:
            yield
        finally:
            await _stop(runtime)

    app = FastAPI(title="jointangles", version="0.1.0", lifespan=lifespan, docs_url=None, redoc_url=None,
                  description="Clinical joint angles from one live camera (see docs/protocol.md).")
    app.state.runtime = runtime
    app.state.metrics = metrics.metrics_registry(runtime)
    _error_handlers(app)
    for module in (health, metrics, streams, tickets, preview, session_routes, subjects, session_imports,
                   admin, pages, ingest, camera, report_info):
        app.include_router(module.router)
    pages.serve_files(app)  # /docs is pages' (Swagger UI from /vendor/, with a CSP); no ReDoc
    guards.install(app, settings)  # Host allow-list; without keys, no cross-site state changes
    app.state.ingest = hub = IngestHub(runtime)
    hub.on_register = lambda link, stream: invite_stream_started(runtime, store, link.session, stream)
    hub.on_unregister = lambda link, stream: invite_stream_ended(runtime, store, link.session)
    bus.owner_of = lambda sid: None if (link := hub.links.get(sid)) is None else link.access
    session_remote.install(runtime, hub)  # other replicas' create/start/stop of sessions recorded here
    return app


async def _start(rt: Runtime) -> None:
    if rt.settings.no_auth:
        log.warning("*** --no-auth: NO API KEYS ARE CHECKED. Development only; bound to %s. ***",
                    rt.settings.host)
    interrupted = await asyncio.to_thread(partial(recover_interrupted, rt.store, holder=holder(rt)))
    if interrupted:
        log.warning("sessions left recording by a stopped server, now marked interrupted: %s",
                    ", ".join(interrupted))
    await rt.bus.start(rt.streams)
    await session_remote.commands_of(rt).start()
    waiting = arm_waiting_sessions(rt, rt.store, now=time.time())  # each ends at its deadline
    if waiting:
        log.info("sessions waiting for their patient to reconnect: %s", ", ".join(waiting))
    if not api_only(rt):
        await _start_own_stream(rt)
    rt.tasks.append(asyncio.create_task(rt.grants.watch(rt), name="grants"))  # sockets follow grants
    rt.tasks.append(asyncio.create_task(keep_leases(rt), name="leases"))  # renew ours, sweep the dead's
    # Everything loaded so far (FastAPI, numpy, scipy, tables: ~120k objects) lives as long as the
    # process. Freezing it keeps full garbage collections short: unfrozen, they paused the loop
    # for up to 108 ms with 200 clients and every client lost the frames of that pause. Then
    # collections only every GC_YOUNG objects that outlive their round (reference cycles are
    # still found, a little later).
    gc.collect()
    gc.freeze()
    young, *older = gc.get_threshold()
    gc.set_threshold(max(young, GC_YOUNG), *older)


def api_only(rt: Runtime) -> bool:
    """Whether this replica has no source of its own (``--source none``): no worker, no ``live``."""
    return NO_SOURCE in (rt.source.source, rt.settings.source)


async def _start_own_stream(rt: Runtime) -> None:
    """The supervised capture worker and the ``live`` stream's pump."""
    sup = await asyncio.to_thread(WorkerSupervisor, rt.source, instance=rt.settings.instance)
    rt.supervisor = sup
    await asyncio.to_thread(sup.start)
    stream = LiveStream(LIVE_STREAM, sup.reader(), monotonic_clock=is_live(rt.source.source),
                        keypoints=rt.settings.preview,
                        extractor=StreamExtractor(filter=rt.settings.filter_spec(), table=rt.settings.table))
    rt.streams[LIVE_STREAM] = stream
    rt.tasks.append(asyncio.create_task(stream.pump(), name="pump live"))


async def _stop(rt: Runtime) -> None:
    await stop_all_recordings(rt, reason="the server shut down while recording")
    for task in rt.tasks:
        await Broadcaster.cancel(task)
    await session_remote.commands_of(rt).close()
    await rt.bus.close()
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

    @app.exception_handler(BusUnavailableError)
    async def bus_unavailable(_: Request, exc: BusUnavailableError) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=503, headers={"Retry-After": "1"})

    @app.exception_handler(ValueError)
    async def invalid(_: Request, exc: ValueError) -> JSONResponse:  # input checks of store/core
        return JSONResponse({"detail": str(exc)}, status_code=422)
