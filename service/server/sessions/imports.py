"""``POST /api/sessions/import`` (``router``): a whole rotation recording from an offline estimator,
stored as a stopped session with its raw and filtered angles, and summarised.

What an upload may cost (issue 12, finding 4): the body must declare its size (``Content-Length``:
411 without, 413 above ``MAX_IMPORT_BYTES``, before a byte of it is read) and is streamed to a
temporary file with a running limit; the ``.npz`` members' declared sizes are checked from the
archive's directory and ``.npy`` headers (``MAX_IMPORT_ARRAY_BYTES`` in all, 413) before anything
is decompressed. Tables are shipped ids only (``?table=`` or the recording's own ``table``): a
path is never opened, whoever names it.
"""

from __future__ import annotations

import asyncio
import tempfile
from pathlib import Path
from typing import IO, Annotated

from fastapi import APIRouter, HTTPException, Query, Request
from starlette.requests import ClientDisconnect

from core.extractor import extract_batch
from core.filters import FilterSpec
from core.io.recording import RecordingError, RecordingTooLarge, load_recording
from core.tables import Table, load_table, shipped_tables
from service.frames import stream_info_of
from service.server.access import Access, requires
from service.server.runtime import RuntimeDep
from service.server.sessions.models import SessionOut, session_out, storable_text
from service.server.sessions.recording import summarise_session
from service.server.sessions.rules import CREATED_BY
from service.store import FrameSeries, Store, provenance_for

__all__ = ["IMPORT_BATCH", "MAX_IMPORT_ARRAY_BYTES", "MAX_IMPORT_BYTES", "import_recording", "router",
           "shipped_table"]

MAX_IMPORT_BYTES = 512 * 1024 * 1024  # the upload as sent (compressed .npz)
MAX_IMPORT_ARRAY_BYTES = 1024 * 1024 * 1024  # its arrays as declared, uncompressed, in all
IMPORT_BATCH = 600  # frames per store append
_WRITE_CHUNK = 1 << 20  # bytes gathered before a write to the temporary file (in a thread)

router = APIRouter()


@router.post("/api/sessions/import", tags=["sessions"], status_code=201)
async def import_recording(request: Request, rt: RuntimeDep,
                           access: Annotated[Access, requires("write_sessions")],
                           subject: Annotated[str, Query(min_length=1, max_length=64)],
                           consent_by: Annotated[str, Query(min_length=1, max_length=200)],
                           exercise: str = "", notes: str = "", table: str | None = None) -> SessionOut:
    """Upload a whole rotation recording (``.npz``, the body, with its ``Content-Length``) from an
    offline estimator (GEM-X, for example): it is stored as a session, extracted and summarised.
    The caller confirms that consent was given by ``consent_by``. ``table``: a shipped table id
    (GET /api/tables), else the recording's own."""
    table = table or None  # an empty ?table= means the recording's own
    try:
        for text in (subject, consent_by, exercise, notes):
            storable_text(text)
    except ValueError as exc:
        raise HTTPException(422, f"subject/consent_by/exercise/notes: {exc}") from None
    if table is not None:
        _shipped_path(table)  # refuse a bad id before the body is read
    length = _declared_length(request)
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "upload.npz"
        await _receive_to(request, path, length)
        return await asyncio.to_thread(_import, rt.store, access, path, subject=subject, exercise=exercise,
                                       notes=notes, table=table, consent_by=consent_by)


def shipped_table(table_id: str) -> Table:
    """The shipped table ``table_id`` (never a path); 422 naming the shipped ids otherwise."""
    return load_table(_shipped_path(table_id))


def _shipped_path(table_id: str) -> Path:
    tables = shipped_tables()
    if table_id not in tables:
        raise HTTPException(422, f"table: no shipped table {table_id[:80]!r}; tables are named by id, "
                                 f"one of {sorted(tables)}")
    return tables[table_id]


def _declared_length(request: Request) -> int:
    """The body's ``Content-Length``: 411 without one, 413 above ``MAX_IMPORT_BYTES``."""
    raw = request.headers.get("content-length")
    if raw is None or not raw.strip().isdigit():
        raise HTTPException(411, "Content-Length required: declare the recording's size in bytes "
                                 f"(at most {MAX_IMPORT_BYTES}); chunked uploads are not accepted")
    length = int(raw)
    if length > MAX_IMPORT_BYTES:
        raise HTTPException(413, f"recording too large: Content-Length {length} bytes > {MAX_IMPORT_BYTES}")
    return length


async def _receive_to(request: Request, path: Path, length: int) -> None:
    """Stream the body into ``path``, stopping (413) as soon as it passes ``length`` or the limit."""
    limit = min(length, MAX_IMPORT_BYTES)
    received = 0
    pending: list[bytes] = []
    with path.open("wb") as f:
        try:
            async for chunk in request.stream():
                received += len(chunk)
                if received > limit:
                    raise HTTPException(413, f"recording too large: more than {limit} bytes sent "
                                             f"(Content-Length {length}, limit {MAX_IMPORT_BYTES})")
                pending.append(chunk)
                if sum(map(len, pending)) >= _WRITE_CHUNK:
                    await asyncio.to_thread(_write, f, pending)
                    pending = []
        except ClientDisconnect:
            raise HTTPException(400, f"the upload ended after {received} of {length} bytes") from None
        await asyncio.to_thread(_write, f, pending)


def _write(f: IO[bytes], chunks: list[bytes]) -> None:
    for chunk in chunks:
        f.write(chunk)


def _import(store: Store, access: Access, path: Path, *, subject: str, exercise: str, notes: str,
            table: str | None, consent_by: str) -> SessionOut:
    """Store an uploaded recording (at ``path``) as a stopped session with its raw and filtered angles."""
    try:
        rec = load_recording(path, max_bytes=MAX_IMPORT_ARRAY_BYTES)
    except RecordingError as exc:
        status = 413 if isinstance(exc, RecordingTooLarge) else 422
        raise HTTPException(status, str(exc).replace(path.name, "the upload")) from None
    table_id = table or rec.table
    if table_id is None:
        raise HTTPException(422, "the recording names no table: pass ?table=")
    tab = shipped_table(table_id)
    try:
        # the raw series is stored with implausible values kept, as the live recorder stores it,
        # so the summary and the exports can count them (docs/conventions.md, Plausibility)
        raw = extract_batch(tab, rec.R, rec.t, segments=rec.segments, root=rec.root, rest=rec.rest,
                            up=rec.up, filter=FilterSpec(kind="none"), blank=False)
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
