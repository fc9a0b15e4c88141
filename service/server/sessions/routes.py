"""The session REST routes (``router``): create, start/stop recording, invite, list, read, export,
delete; a subject's erasure and progress; the audit log and the shipped calibrations.

Every read, export or deletion of a session is written to the audit log with the caller's key
id. Who may create, start, stop, read and export a session is ``rules`` (one ownership rule; a
session the caller may not act on answers 404, as a missing one); what recording does is
``recording``. A stop ends the session's open sockets (``Runtime.grants``).
"""

from __future__ import annotations

import contextlib
import ipaddress
import json
import tempfile
from pathlib import Path
from typing import Annotated, Any
from urllib.parse import urlencode, urlsplit

import numpy as np
from fastapi import APIRouter, HTTPException, Query, Request
from fastapi.responses import PlainTextResponse, Response

from core.extractor import blank_implausible
from core.io.motfile import write_csv, write_mot
from core.tables import load_table, shipped_tables
from service.server.access import Access, requires
from service.server.ingest.link import HubDep, IngestHub
from service.server.runtime import RuntimeDep
from service.server.sessions import remote
from service.server.sessions.models import (
    InviteCreate,
    InviteOut,
    SessionCreate,
    SessionOut,
    SessionPage,
    session_out,
)
from service.server.sessions.recording import (
    SUMMARY_VERSION,
    attach,
    detach,
    end_waiting_session,
    stream_provenance,
    summarise_session,
)
from service.server.sessions.rules import (
    CREATED_BY,
    may_create_on,
    may_read_session,
    may_record_on,
    preview_refusal,
)
from service.store import (
    InviteScope,
    NotFoundError,
    RecorderError,
    Session,
    SessionState,
    SessionStateError,
    Store,
)

__all__ = ["STOPPED_BY_CLINICIAN", "patient_link", "router"]

STOPPED_BY_CLINICIAN = "the session stopped: the clinician ended it"  # to an invite's own socket

router = APIRouter()


def _get(store: Store, session_id: str) -> Session:
    try:
        return store.get_session(session_id)
    except NotFoundError:
        raise HTTPException(404, f"no session {session_id!r}") from None


def _invite_scopes(names: list[str]) -> frozenset[InviteScope]:
    """An invite's scopes from their names; 422 naming what is wrong (``finish`` rides on the
    ingest connection, so it needs ``ingest``)."""
    try:
        scopes = frozenset(InviteScope(s) for s in names)
    except ValueError:
        raise HTTPException(422, f"scopes: expected some of {[s.value for s in InviteScope]}, "
                                 f"got {names}") from None
    if InviteScope.FINISH in scopes and InviteScope.INGEST not in scopes:
        raise HTTPException(422, "scopes: 'finish' needs 'ingest' (the patient finishes on the "
                                 f"ingest connection), got {names}")
    return scopes


def _readable(store: Store, session_id: str, access: Access) -> Session:
    """The session if ``access`` may act on it (``rules.may_read_session``); else 404, as for a
    missing one, so a device learns nothing about others' session ids."""
    session = None
    with contextlib.suppress(NotFoundError):
        session = store.get_session(session_id)
    if session is not None and may_read_session(access, session):
        return session
    raise HTTPException(404, f"no session {session_id!r}")


def _ingester(hub: IngestHub, stream_id: str) -> Access | None:
    """The access of the connection ingesting ``stream_id``, None for none (``live``)."""
    link = hub.links.get(stream_id)
    return None if link is None else link.access


def _owner(hub: IngestHub, stream_id: str) -> str | None:
    """The actor ingesting ``stream_id`` (its ingest or camera link), None for none (``live``)."""
    link = hub.links.get(stream_id)
    return None if link is None else link.access.actor


@router.post("/api/sessions", tags=["sessions"], status_code=201)
def create(body: SessionCreate, rt: RuntimeDep, hub: HubDep,
           access: Annotated[Access, requires("write_sessions")]) -> SessionOut:
    """A new session for a subject pseudonym; consent is recorded with it. A device: only on
    ``live`` or a stream it ingests itself."""
    if not body.consent.given:
        raise HTTPException(422, "consent.given must be true to record a session")
    if (own := rt.bus.local_id(body.stream)) not in (None, body.stream):
        body = body.model_copy(update={"stream": own})  # this replica's registry name: live-<me> -> live
    stream = rt.streams.get(body.stream)
    if stream is None and (elsewhere := remote.create_elsewhere(rt, body, access)) is not None:
        return elsewhere  # another replica's stream: created there, its answer (sessions.remote)
    refusal = None if stream is None else preview_refusal(body.stream, _ingester(hub, body.stream))
    if refusal is not None:  # for every role: nobody records a preview
        raise HTTPException(409, refusal)
    if stream is None or not may_create_on(access, body.stream, _owner(hub, body.stream)):
        raise HTTPException(404, f"no live stream {body.stream!r}")
    prov = stream_provenance(rt, stream, {CREATED_BY: access.actor})
    session = rt.store.create_session(subject=body.subject, exercise=body.exercise, notes=body.notes,
                                      consent=body.consent.model_dump(), provenance=prov)
    rt.store.audit(actor=access.actor, action="create", session_id=session.id, subject=session.subject)
    return session_out(session)


@router.post("/api/sessions/{session_id}/start", tags=["sessions"])
def start(session_id: str, rt: RuntimeDep, hub: HubDep,
          access: Annotated[Access, requires("write_sessions")]) -> SessionOut:
    """Start recording the session's stream (it must be producing frames). A device: only its
    own session, on ``live`` or a stream it still ingests itself."""
    store = rt.store
    session = _readable(store, session_id, access)
    if (elsewhere := remote.start_elsewhere(rt, session, access)) is not None:
        return elsewhere  # another replica's stream: recorded there, under its lease
    stream_id = str(session.provenance.get("stream", "live"))
    if not may_record_on(access, session, _owner(hub, stream_id)):
        raise HTTPException(404, f"no session {session_id!r}")
    stream = rt.streams.get(stream_id)
    refusal = None if stream is None else preview_refusal(stream_id, _ingester(hub, stream_id))
    if refusal is not None:  # the stream's name was freed and taken by a preview
        raise HTTPException(409, refusal)
    if stream is None or stream.extractor.info is None:
        raise HTTPException(409, "the session's stream has no frames yet; try again shortly")
    if session_id in rt.recordings:
        raise HTTPException(409, f"session {session_id} is already recording")
    try:
        rt.recordings[session_id] = attach(rt, store, session, stream)
    except SessionStateError as exc:
        raise HTTPException(409, str(exc)) from None
    store.audit(actor=access.actor, action="start", session_id=session_id, subject=session.subject)
    return session_out(store.get_session(session_id))


@router.post("/api/sessions/{session_id}/stop", tags=["sessions"])
def stop(session_id: str, rt: RuntimeDep,
         access: Annotated[Access, requires("write_sessions")]) -> SessionOut:
    """Stop recording; the summary is computed from the raw series; the session's sockets end.
    A device: only its own session. 409 when the recorder had failed (the session is then
    interrupted; what was stored before the failure stays readable)."""
    store = rt.store
    session = _readable(store, session_id, access)
    active = rt.recordings.pop(session_id, None)
    if active is None and (elsewhere := remote.stop_elsewhere(rt, session, access)) is not None:
        return elsewhere  # recorded by another replica: stopped there
    if active is None and end_waiting_session(rt, store, session_id, "stopped by " + access.actor):
        store.audit(actor=access.actor, action="stop", session_id=session_id, subject=session.subject)
        return session_out(store.get_session(session_id))  # left waiting by a previous process
    if active is None:
        raise HTTPException(409, f"session {session_id} is not recording (state {session.state.value})")
    try:
        detach(active, interrupted=False)
    except RecorderError as exc:
        store.audit(actor=access.actor, action="stop", session_id=session_id, subject=session.subject,
                    detail={"failed": str(exc)[:300]})
        raise HTTPException(409, f"session {session_id}: the recording had failed, so the session is "
                                 f"marked interrupted, not stopped ({exc}; cause: {exc.__cause__!r:.200}); "
                                 f"the frames stored before the failure can be read") from None
    finally:
        rt.grants.end_session(session_id, "the session stopped")
        rt.grants.end_feeders(session_id, STOPPED_BY_CLINICIAN)
    store.audit(actor=access.actor, action="stop", session_id=session_id, subject=session.subject)
    if store.get_session(session_id).n_frames:
        summarise_session(store, session_id, latency_ms=active.latency_ms)
    return session_out(store.get_session(session_id))


@router.post("/api/sessions/{session_id}/invites", tags=["sessions"], status_code=201)
def invite(session_id: str, body: InviteCreate, rt: RuntimeDep, request: Request,
           access: Annotated[Access, requires("read_sessions")]) -> InviteOut:
    """A link token for a patient at home: only this session's camera or landmark ingest and
    its own angle stream (``/ws/sessions/{id}?invite=...``), until it expires. ``link`` is the
    patient's page on ``--public-url`` (else the address this request came to)."""
    store = rt.store
    session = _get(store, session_id)
    scopes = _invite_scopes(body.scopes)
    record, token = store.create_invite(session_id, ttl_s=body.ttl_s, scopes=scopes)
    store.audit(actor=access.actor, action="invite", session_id=session_id, subject=session.subject,
                detail={"invite": record.id, "scopes": sorted(s.value for s in scopes)})
    link, warning = patient_link(rt.settings.public_url or str(request.base_url), session_id, token)
    return InviteOut(invite_id=record.id, session_id=session_id, token=token,
                     scopes=sorted(s.value for s in scopes), expires_at=record.expires_at,
                     link=link, link_warning=warning)


def patient_link(base: str, session_id: str, token: str) -> tuple[str, str | None]:
    """The patient's page for an invite, ``<base>/live#session=<id>&invite=<token>``, and a warning
    when ``base`` is a loopback address (only this machine can open it). The token goes in the
    fragment: a browser never sends a fragment, so it stays out of server and proxy logs."""
    base = base.rstrip("/")
    fragment = urlencode({"session": session_id, "invite": token})
    host = (urlsplit(base).hostname or "").lower()
    try:
        loopback = host == "localhost" or ipaddress.ip_address(host).is_loopback
    except ValueError:
        loopback = False
    warning = (f"this link points at {host}, this computer's own loopback address: a patient's "
               "device cannot open it. Start the service with --public-url <the address patients "
               "use> (JOINTANGLES_PUBLIC_URL)") if loopback else None
    return f"{base}/live#{fragment}", warning


@router.get("/api/sessions", tags=["sessions"])
def listing(rt: RuntimeDep, access: Annotated[Access, requires("read_sessions")], subject: str | None = None,
            exercise: str | None = None,
            since: Annotated[float | None, Query(ge=0, le=1e11)] = None,
            until: Annotated[float | None, Query(ge=0, le=1e11)] = None,
            state: SessionState | None = None, limit: Annotated[int, Query(ge=1, le=1000)] = 50,
            offset: Annotated[int, Query(ge=0, le=10**9)] = 0) -> SessionPage:
    """Sessions, newest first; ``since``/``until`` are Unix seconds of creation."""
    store = rt.store
    page = store.list_sessions(subject=subject, exercise=exercise, since=since, until=until,
                               state=state, limit=limit, offset=offset)
    store.audit(actor=access.actor, action="list", subject=subject,
                detail={"exercise": exercise, "count": len(page.items)})
    items = [session_out(s).model_copy(update={"key_figures": _key_figures(_summary_data(store, s.id))})
             for s in page.items]
    return SessionPage(items=items, total=page.total, limit=page.limit, offset=page.offset)


@router.get("/api/sessions/{session_id}", tags=["sessions"])
def read(session_id: str, rt: RuntimeDep, access: Annotated[Access, requires(None)]) -> SessionOut:
    """One session (clinician, admin; a device: the sessions it created)."""
    session = _readable(rt.store, session_id, access)
    rt.store.audit(actor=access.actor, action="read", session_id=session_id, subject=session.subject)
    return session_out(session)


@router.get("/api/sessions/{session_id}/summary", tags=["sessions"])
def summary(session_id: str, rt: RuntimeDep, access: Annotated[Access, requires(None)]) -> dict[str, Any]:
    """The session's summary (recomputed when missing, e.g. after an interruption); who may
    read it as for the session. Its times (repetition start/peak/end, gait swing peaks and
    contacts) are seconds from the session's first frame, as in the CSV/.mot exports."""
    store = rt.store
    session = _readable(store, session_id, access)
    store.audit(actor=access.actor, action="read_summary", session_id=session_id, subject=session.subject)
    stored = store.get_summary(session_id)
    if stored is not None and stored.version == SUMMARY_VERSION:
        return dict(stored.data)
    if stored is not None:  # an older summary on the stream's clock: rebased once, kept
        t = store.read_series(session_id).t
        if not len(t):
            return dict(stored.data)
        data = summary_rebased(stored.data, float(t[0]))
        store.put_summary(session_id, data, version=SUMMARY_VERSION)
        return data
    if session.state is SessionState.RECORDING:
        raise HTTPException(409, "the session is still recording; stop it first")
    return summarise_session(store, session_id)


def summary_rebased(data: Any, t0: float) -> dict[str, Any]:
    """A summary computed on the stream's clock (before ``SUMMARY_VERSION`` /2) with its times
    moved to seconds from the session's first frame at stream time ``t0``."""
    out = json.loads(json.dumps(data))
    reps = out.get("repetitions") or {}
    for event in reps.get("events") or []:
        for key in ("t_start", "t_peak", "t_end"):
            if isinstance(event.get(key), int | float):
                event[key] -= t0
    gait = out.get("gait") or {}
    for side in (gait.get("right"), gait.get("left")):
        for key in ("swing_peaks_s", "contacts_s"):
            if side and isinstance(side.get(key), list):
                side[key] = [v - t0 if isinstance(v, int | float) else v for v in side[key]]
    return dict(out)


def _export(store: Store, session_id: str, access: Access, fmt: str, series: str
            ) -> tuple[Session, np.ndarray, np.ndarray, dict[str, str]]:
    """The times to export (seconds from the session's first frame, so the first row is 0, not
    the stream's clock), the series, invalid frames and implausible values blanked (NaN), and
    the response headers that count the latter.

    The plausibility rule (``core.extractor.blank_implausible``, docs/conventions.md) is applied
    to what is read: to the raw series (the live recorder keeps its values, so that they can be
    counted) and to the exported one, so a sample outside its joint limits in either is blanked
    in both exports, and a session stored before the rule is blanked as well.
    ``X-Implausible-Samples``: a JSON object, channel -> samples blanked (channels with none
    left out); ``X-Implausible-Total``: their sum."""
    session = _readable(store, session_id, access)
    data = store.read_series(session_id)
    store.audit(actor=access.actor, action=f"export_{fmt}", session_id=session_id,
                subject=session.subject, detail={"series": series, "frames": data.n})
    names = list(session.channels)
    raw = data.raw.astype(np.float64)
    raw[~data.valid] = np.nan
    angles = raw if series == "raw" else data.filtered.astype(np.float64)
    angles[~data.valid] = np.nan
    angles, outside = blank_implausible(angles, names)
    bad = outside | blank_implausible(raw, names)[1]
    angles[bad] = np.nan
    counts = {n: int(c) for n, c in zip(names, bad.sum(axis=0).tolist(), strict=True) if c}
    headers = {"X-Implausible-Samples": json.dumps(counts, separators=(",", ":")),
               "X-Implausible-Total": str(sum(counts.values()))}
    return session, session_time(data.t), angles, headers


def session_time(t: np.ndarray) -> np.ndarray:
    """Stream-clock seconds ``t [T]`` -> seconds from the session's first frame (``t[0]`` -> 0)."""
    return t - t[0] if len(t) else t.copy()


@router.get("/api/sessions/{session_id}/angles.csv", tags=["sessions"], response_class=PlainTextResponse)
def angles_csv(session_id: str, rt: RuntimeDep, access: Annotated[Access, requires(None)],
               series: Annotated[str, Query(pattern="^(raw|filtered)$")] = "filtered") -> Response:
    """``time,<channels>`` in degrees; ``series`` raw or (live-)filtered. ``time``: seconds from
    the session's first recorded frame (the first row is 0; the summary's times use the same
    origin). Empty cells: no pose, or a value outside its joint limits (counted in
    ``X-Implausible-Samples``)."""
    session, t, angles, counts = _export(rt.store, session_id, access, "csv", series)
    return Response(_text(write_csv, t, angles, session.channels), media_type="text/csv",
                    headers={"Content-Disposition": f'attachment; filename="{session_id}.csv"', **counts})


@router.get("/api/sessions/{session_id}/angles.mot", tags=["sessions"], response_class=PlainTextResponse)
def angles_mot(session_id: str, rt: RuntimeDep, access: Annotated[Access, requires(None)],
               series: Annotated[str, Query(pattern="^(raw|filtered)$")] = "filtered") -> Response:
    """An OpenSim motion file (degrees). ``time``: seconds from the session's first recorded
    frame (the first row is 0, as in the CSV). ``NaN``: no pose, or a value outside its joint
    limits (counted in ``X-Implausible-Samples``)."""
    session, t, angles, counts = _export(rt.store, session_id, access, "mot", series)
    return Response(_text(write_mot, t, angles, session.channels), media_type="text/plain",
                    headers={"Content-Disposition": f'attachment; filename="{session_id}.mot"', **counts})


@router.delete("/api/sessions/{session_id}", tags=["sessions"], status_code=204)
def delete(session_id: str, rt: RuntimeDep, access: Annotated[Access, requires("delete")]) -> Response:
    session = _get(rt.store, session_id)
    if session_id in rt.recordings or session.state is SessionState.RECORDING:  # here or on another replica
        raise HTTPException(409, "stop the session before deleting it")
    rt.store.delete_session(session_id, actor=access.actor)
    for end in (rt.grants.end_session, rt.grants.end_feeders):  # its sockets, on every replica
        end(session_id, "the session was deleted")
    return Response(status_code=204)


@router.get("/api/audit", tags=["admin"])
def audit_log(rt: RuntimeDep, _: Annotated[Access, requires("admin")], session_id: str | None = None,
              subject: str | None = None, limit: Annotated[int, Query(ge=1, le=1000)] = 100,
              offset: Annotated[int, Query(ge=0, le=10**9)] = 0) -> dict[str, Any]:
    page = rt.store.list_audit(session_id=session_id, subject=subject, limit=limit, offset=offset)
    return {"total": page.total, "items": [
        {"at": e.at, "actor": e.actor, "action": e.action, "session_id": e.session_id,
         "subject": e.subject, "detail": e.detail} for e in page.items]}


@router.get("/api/calibrations", tags=["calibrations"])
def calibrations() -> list[dict[str, Any]]:
    """The shipped calibration tables and whether their output may be presented as clinical."""
    out = []
    for name in sorted(shipped_tables()):
        t = load_table(name)
        out.append({"id": t.id, "version": t.version, "title": t.title, "body_model": t.body_model,
                    "status": t.status, "clinical": t.is_clinical,
                    "channels": len(t.channels),
                    "clinical_channels": sum(c.clinical for c in t.channels)})
    return out


remote.answer_with(create=create, start=start, stop=stop)  # other replicas' commands run these


def _text(writer: Any, t: np.ndarray, angles: np.ndarray, names: Any) -> str:
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "out"
        writer(path, t, angles, list(names))
        return path.read_text(encoding="utf-8")


def _summary_data(store: Store, session_id: str) -> Any:
    summary = store.get_summary(session_id)
    return None if summary is None else summary.data


def _key_figures(summary: Any) -> dict[str, Any]:
    if not summary:
        return {"rom_deg": {}, "repetitions": None, "cadence_steps_per_min": None}
    rom = {c["name"]: c.get("rom_deg") for c in summary.get("channels", []) if c.get("role") == "clinical"}
    reps = summary.get("repetitions") or {}
    gait = summary.get("gait") or {}
    return {"rom_deg": rom, "repetitions": reps.get("count"),
            "cadence_steps_per_min": gait.get("cadence_steps_per_min")}
