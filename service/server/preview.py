"""The opt-in camera preview over HTTP: ``GET /api/preview.mjpg`` and ``GET /api/preview.jpg``.

Only with ``Settings.preview`` (``--preview``); otherwise both answer 404 and no image ever
leaves the worker. The worker publishes a downscaled JPEG at most 15 times a second into the
supervisor's preview slot (service/shm/preview.py); here each client polls the slot at
``POLL_HZ`` and is sent each new image once, latest wins (a slow client gets fewer images,
never a backlog). Nothing is written to disk.

Access: the ``read_streams`` permission (clinician, admin) by API key header, or a single-use
``?ticket=`` from ``POST /api/tickets`` for that path, since an ``<img>`` cannot send headers.
The ticket is spent when the request arrives; the stream then stays open until the client
leaves or the service stops (its slot reports ``owner_closed``, or uvicorn's graceful-shutdown
timeout cancels the response).
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from typing import Any

from fastapi import APIRouter, HTTPException, Request
from fastapi.responses import Response, StreamingResponse

from service.server.access import KeyDep, allowed, client_address, resolve_access
from service.server.runtime import Runtime, RuntimeDep
from service.shm.preview import PreviewImage, PreviewReader

__all__ = ["BOUNDARY", "MJPEG_PATH", "POLL_HZ", "SNAPSHOT_PATH", "router"]

MJPEG_PATH = "/api/preview.mjpg"
SNAPSHOT_PATH = "/api/preview.jpg"
BOUNDARY = "frame"
POLL_HZ = 30.0
SNAPSHOT_WAIT_S = 2.0  # how long /api/preview.jpg waits for a first image
NO_STORE = {"Cache-Control": "no-store", "X-Content-Type-Options": "nosniff"}
_JPEG: dict[str, Any] = {"content": {"image/jpeg": {}}, "description": "the newest image"}

router = APIRouter(tags=["streams"])


@router.get(MJPEG_PATH, response_class=StreamingResponse,
            responses={200: {"content": {f"multipart/x-mixed-replace; boundary={BOUNDARY}": {}},
                             "description": "one JPEG part per new image"}})
async def preview_mjpeg(request: Request, rt: RuntimeDep, key: KeyDep,
                        ticket: str | None = None) -> StreamingResponse:
    """The server camera's preview as MJPEG (only with ``--preview``; clinician, admin).
    Browsers: ``<img src="/api/preview.mjpg?ticket=...">`` with a ticket for this path."""
    reader = await _reader(rt, request, key, ticket)
    return StreamingResponse(_parts(reader), headers=NO_STORE,
                             media_type=f"multipart/x-mixed-replace; boundary={BOUNDARY}")


@router.get(SNAPSHOT_PATH, response_class=Response, responses={200: _JPEG})
async def preview_snapshot(request: Request, rt: RuntimeDep, key: KeyDep,
                           ticket: str | None = None) -> Response:
    """The newest preview image as one JPEG (only with ``--preview``; clinician, admin)."""
    reader = await _reader(rt, request, key, ticket)
    try:
        image = await _first(reader, SNAPSHOT_WAIT_S)
    finally:
        reader.close()
    if image is None:
        raise HTTPException(503, "no preview image yet: the worker has not estimated a frame",
                            headers={"Retry-After": "1"})
    return Response(image.jpeg, media_type="image/jpeg",
                    headers={**NO_STORE, "X-Capture-Time": repr(image.t)})


async def _reader(rt: Runtime, request: Request, key: str | None, ticket: str | None) -> PreviewReader:
    """Check access (401/403), then that the preview is on (404); a reader of the slot."""
    access = await asyncio.to_thread(resolve_access, rt, key=key, ticket=ticket, path=request.url.path,
                                     client=client_address(request))
    if access is None:
        raise HTTPException(401, "a valid ticket (?ticket=, from POST /api/tickets for this path) "
                                 "or an API key (Authorization: Bearer <key>) is required")
    if not allowed(access.role, "read_streams"):
        raise HTTPException(403, f"role {access.role!r} may not watch the camera preview")
    if not rt.settings.preview:
        raise HTTPException(404, "the camera preview is off: start the service with --preview "
                                 "(JOINTANGLES_PREVIEW=1) to send it")
    if rt.source.source.startswith("replay:"):
        raise HTTPException(404, "the service's source is a replay of rotations: it has no images")
    reader = None if rt.supervisor is None else rt.supervisor.preview_reader()
    if reader is None:
        raise HTTPException(503, "the camera preview is not running yet", headers={"Retry-After": "1"})
    return reader


def _part(image: PreviewImage) -> bytes:
    head = (f"--{BOUNDARY}\r\nContent-Type: image/jpeg\r\nContent-Length: {len(image.jpeg)}\r\n"
            f"X-Capture-Time: {image.t!r}\r\n\r\n")
    return head.encode("ascii") + image.jpeg + b"\r\n"


async def _parts(reader: PreviewReader) -> AsyncIterator[bytes]:
    """Each new image as one multipart part, until the slot's owner closes it (the client's
    leaving cancels this generator)."""
    try:
        last = 0
        while not reader.owner_closed:
            image = reader.latest(after=last)
            if image is not None:
                last = image.seq
                yield _part(image)
            await asyncio.sleep(1.0 / POLL_HZ)
    finally:
        reader.close()


async def _first(reader: PreviewReader, timeout: float) -> PreviewImage | None:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    while True:
        image = reader.latest()
        if image is not None or reader.owner_closed or loop.time() >= deadline:
            return image
        await asyncio.sleep(1.0 / POLL_HZ)
