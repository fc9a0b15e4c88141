"""The subject routes (``router``): a subject's erasure and progress over sessions.

``POST /api/subjects/erase`` takes the pseudonym in the JSON body, so any stored pseudonym can be
erased, also one from before the charset rule (``service.store.base.check_subject``) that a path
segment cannot hold (``/``); ``POST /api/subjects/{subject}/erase`` stays for compatibility with
pseudonyms that fit a path segment. Erasure deletes every session of the subject with its series,
summaries and invites; the audit log keeps a keyed hash of the pseudonym, never the pseudonym.
"""

from __future__ import annotations

import logging
from typing import Annotated, Any

from fastapi import APIRouter, HTTPException
from pydantic import BaseModel, Field

from service.server.access import Access, requires
from service.server.runtime import Runtime, RuntimeDep
from service.server.sessions.routes import _key_figures
from service.store import NotFoundError

__all__ = ["EraseRequest", "router"]

router = APIRouter()
log = logging.getLogger("jointangles")


class EraseRequest(BaseModel):
    """Whose data to erase: a stored pseudonym, exactly as the sessions hold it."""

    subject: str = Field(min_length=1, max_length=64, description="the pseudonym, exactly as stored")


def _erase(rt: Runtime, subject: str, access: Access) -> dict[str, Any]:
    subject = subject.strip()
    for active in list(rt.recordings.values()):
        try:
            recording = rt.store.get_session(active.session_id)
        except NotFoundError:
            continue
        if recording.subject == subject:
            raise HTTPException(409, "stop the subject's recording sessions first")
    report = rt.store.erase_subject(subject, actor=access.actor)
    if not report.wal_checkpointed:
        log.warning("erasure %d: the WAL checkpoint stayed busy (readers); the erased data leaves the "
                    "write-ahead log at a later checkpoint", report.audit_id)
    return {"subject": subject, "sessions": list(report.session_ids), "frames": report.n_frames,
            "wal_checkpointed": report.wal_checkpointed}


@router.post("/api/subjects/erase", tags=["subjects"])
def erase(body: EraseRequest, rt: RuntimeDep,
          access: Annotated[Access, requires("delete")]) -> dict[str, Any]:
    """Delete every session of the subject named in the body, with its series, summaries and
    invites; the audit log stays, naming the subject only by a keyed hash. ``wal_checkpointed``
    false: readers kept the write-ahead log busy, and the data leaves it at a later checkpoint."""
    return _erase(rt, body.subject, access)


@router.post("/api/subjects/{subject}/erase", tags=["subjects"])
def erase_by_path(subject: str, rt: RuntimeDep,
                  access: Annotated[Access, requires("delete")]) -> dict[str, Any]:
    """As ``POST /api/subjects/erase``, the pseudonym in the path (kept for compatibility; a
    pseudonym with ``/`` can be erased only through the body)."""
    return _erase(rt, subject, access)


@router.get("/api/subjects/{subject}/progress", tags=["subjects"])
def progress(subject: str, rt: RuntimeDep,
             access: Annotated[Access, requires("read_sessions")]) -> list[dict[str, Any]]:
    """Each session's key figures over time (ROM per clinical channel, repetitions, cadence)."""
    store = rt.store
    page = store.list_sessions(subject=subject, limit=1000)
    store.audit(actor=access.actor, action="read_progress", subject=subject)
    out = []
    for s in sorted(page.items, key=lambda s: s.created_at):
        summ = store.get_summary(s.id)
        out.append({"session": s.id, "created_at": s.created_at, "exercise": s.exercise,
                    "state": s.state.value, **_key_figures(None if summ is None else summ.data)})
    return out
