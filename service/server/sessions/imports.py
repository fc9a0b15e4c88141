"""``POST /api/sessions/import`` (``router``): a whole rotation recording from an offline estimator,
stored as a stopped session with its raw and filtered angles, and summarised."""

from __future__ import annotations

import asyncio
import tempfile
from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, HTTPException, Query, Request

from core.extractor import extract_batch
from core.filters import FilterSpec
from core.io.recording import RecordingError, load_recording
from core.tables import load_table
from service.frames import stream_info_of
from service.server.access import Access, requires
from service.server.runtime import RuntimeDep
from service.server.sessions.models import SessionOut, session_out, storable_text
from service.server.sessions.recording import summarise_session
from service.server.sessions.rules import CREATED_BY
from service.store import FrameSeries, Store, provenance_for

__all__ = ["IMPORT_BATCH", "MAX_IMPORT_BYTES", "import_recording", "router"]

MAX_IMPORT_BYTES = 512 * 1024 * 1024
IMPORT_BATCH = 600  # frames per store append

router = APIRouter()


@router.post("/api/sessions/import", tags=["sessions"], status_code=201)
async def import_recording(request: Request, rt: RuntimeDep,
                           access: Annotated[Access, requires("write_sessions")],
                           subject: Annotated[str, Query(min_length=1, max_length=64)],
                           consent_by: Annotated[str, Query(min_length=1, max_length=200)],
                           exercise: str = "", notes: str = "", table: str | None = None) -> SessionOut:
    """Upload a whole rotation recording (``.npz``, the body) from an offline estimator
    (GEM-X, for example): it is stored as a session, extracted and summarised. The caller
    confirms that consent was given by ``consent_by``."""
    table = table or None  # an empty ?table= means the recording's own
    try:
        for text in (subject, consent_by, exercise, notes):
            storable_text(text)
    except ValueError as exc:
        raise HTTPException(422, f"subject/consent_by/exercise/notes: {exc}") from None
    body = await request.body()
    if len(body) > MAX_IMPORT_BYTES:
        raise HTTPException(413, f"recording too large: {len(body)} bytes > {MAX_IMPORT_BYTES}")
    return await asyncio.to_thread(_import, rt.store, access, body, subject=subject, exercise=exercise,
                                   notes=notes, table=table, consent_by=consent_by)


def _import(store: Store, access: Access, body: bytes, *, subject: str, exercise: str, notes: str,
            table: str | None, consent_by: str) -> SessionOut:
    """Store an uploaded recording as a stopped session with its raw and filtered angles."""
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "upload.npz"
        path.write_bytes(body)
        try:
            rec = load_recording(path)
        except RecordingError as exc:
            raise HTTPException(422, str(exc).replace("upload.npz", "the upload")) from None
    table_id = table or rec.table
    if table_id is None:
        raise HTTPException(422, "the recording names no table: pass ?table=")
    try:
        tab = load_table(table_id)
        raw = extract_batch(tab, rec.R, rec.t, segments=rec.segments, root=rec.root, rest=rec.rest,
                            up=rec.up, filter=FilterSpec(kind="none"))
        filt = extract_batch(tab, rec.R, rec.t, segments=rec.segments, root=rec.root, rest=rec.rest,
                             up=rec.up)
    except ValueError as exc:
        raise HTTPException(422, f"cannot extract the recording with table {table_id!r}: {exc}") from None
    prov = provenance_for(tab, estimator=f"import ({rec.source or 'offline estimator'})", model_version=None,
                          filter=FilterSpec(), source="upload")
    prov[CREATED_BY] = access.actor
    session = store.create_session(subject=subject, exercise=exercise, notes=notes,
                                   consent={"given": True, "by": consent_by, "text": "confirmed on upload"},
                                   provenance=prov)
    info = stream_info_of(rec, estimator="import", table=tab, keypoints=False)
    store.start_session(session.id, stream=info, channels=[c.name for c in raw.channels])
    for a in range(0, rec.n_frames, IMPORT_BATCH):
        b = min(a + IMPORT_BATCH, rec.n_frames)
        store.append_frames(session.id, FrameSeries(
            t=rec.t[a:b], valid=raw.valid[a:b], reasons=[r or "" for r in raw.reasons[a:b]],
            raw=raw.angles[a:b], filtered=filt.angles[a:b], R=rec.R[a:b],
            root=None if rec.root is None else rec.root[a:b]))
    store.stop_session(session.id)
    store.audit(actor=access.actor, action="import", session_id=session.id, subject=subject,
                detail={"frames": rec.n_frames, "table": tab.id})
    summarise_session(store, session.id)
    return session_out(store.get_session(session.id))
