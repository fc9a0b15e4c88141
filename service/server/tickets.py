"""``POST /api/tickets``: a single-use ticket for one WebSocket path or preview URL (browsers
cannot send headers there); ``access.TicketBook`` keeps them."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, HTTPException
from pydantic import BaseModel

from service.server.access import Access, allowed, requires
from service.server.runtime import RuntimeDep
from service.server.sessions.rules import may_watch_session, watched_session

__all__ = ["TicketRequest", "TicketResponse", "router"]

router = APIRouter(tags=["auth"])


class TicketRequest(BaseModel):
    path: str


class TicketResponse(BaseModel):
    ticket: str
    path: str
    expires_in_s: float


@router.post("/api/tickets")
def ticket(body: TicketRequest, rt: RuntimeDep,
           access: Annotated[Access, requires("write_sessions")]) -> TicketResponse:
    """A single-use ticket for one WebSocket path (browsers cannot send headers there); the
    caller's role must be allowed on that path (watching: clinician/admin, and a session's
    own device for ``/ws/sessions/{id}``: another's session answers 404, as a missing one;
    ingest: device/admin, and a clinician for a preview of their own webcam (``access.PREVIEW_ROLES``);
    camera: device/admin)."""
    action = {"/ws/ingest": "ingest", "/ws/camera": "camera"}.get(body.path, "read_streams")
    watched = watched_session(body.path)
    if not allowed(access.role, action):
        if watched is None:
            raise HTTPException(403, f"role {access.role!r} may not open {body.path}")
        if not may_watch_session(rt.store, access, watched):
            raise HTTPException(404, f"no session {watched!r}")
    return TicketResponse(ticket=rt.tickets.issue(access, body.path), path=body.path,
                          expires_in_s=rt.tickets.ttl_s)
