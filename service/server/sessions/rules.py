"""The one ownership rule: who may create, start, stop, read, watch and export which session.

- A role allowed to read sessions (clinician, admin) acts on every session and may create one on
  any live stream, as before.
- A ``device`` key may create a session only on the service's own source (``live``) and on a
  stream it ingests itself (the stream's ingest ``Link`` was opened by the same key), and may
  start, stop, read, watch and export only the sessions it created (its actor is the session's
  provenance ``created_by``); it starts one only while the session's stream is still ``live`` or
  its own. Anything else is answered as if the session did not exist (404), so a device learns
  nothing about other sessions' ids.
- An invite (``Access.session_id`` set) only watches or feeds its own session; it never creates or
  owns one, and nor does a key without a readable id (``key:unknown``).
- A *preview* stream (an ingest opened by a role in ``access.PREVIEW_ROLES``: a clinician trying
  their own webcam) is never recorded: creating or starting a session on it is refused for every
  role (``preview_refusal``: 409 with the reason), and only the key that opened it may see it in
  ``/api/streams`` or watch it (``may_watch_stream``), as it sees its own socket's frames.

Routes and sockets use these functions and nothing else; ``owner`` arguments are the ``actor`` of
the access that ingests a stream (``None``: no ingest connection, e.g. ``live``).
"""

from __future__ import annotations

from service.server.access import PREVIEW_ROLES, Access, allowed
from service.server.runtime import LIVE_STREAM
from service.store import NotFoundError, Session, Store

__all__ = ["CREATED_BY", "is_preview", "may_create_on", "may_read_session", "may_record_on",
           "may_watch_session", "may_watch_stream", "preview_refusal", "watched_session"]

#: The provenance key naming who created a session: the creator's ``Access.actor`` (``key:<id>``).
CREATED_BY = "created_by"


def _is_key(access: Access) -> bool:
    """A caller identified by one readable API key (not an invite, not ``key:unknown``)."""
    return (access.session_id is None and access.actor.startswith("key:")
            and access.actor != "key:unknown")


def may_create_on(access: Access, stream_id: str, owner: str | None) -> bool:
    """Whether ``access`` may create a session on stream ``stream_id``, ingested by ``owner``."""
    if access.session_id is not None:
        return False
    if allowed(access.role, "read_sessions"):
        return True
    return (access.role == "device" and _is_key(access)
            and (stream_id == LIVE_STREAM or owner == access.actor))


def may_read_session(access: Access, session: Session, *, action: str = "read_sessions") -> bool:
    """Whether ``access`` may act on ``session``: read its record, summary and exports, start and
    stop it, or with ``action="read_streams"`` watch its live frames.

    A role allowed to ``action`` (clinician, admin) acts on every session; a ``device`` key only
    on the sessions it created; an invite watches only its own session (``read_streams``).
    """
    if access.session_id is not None:
        return action == "read_streams" and access.session_id == session.id
    if allowed(access.role, action):
        return True
    creator = session.provenance.get(CREATED_BY)
    return (access.role == "device" and _is_key(access) and isinstance(creator, str)
            and creator == access.actor)


def may_record_on(access: Access, session: Session, owner: str | None) -> bool:
    """Whether ``access`` may start ``session`` now, its stream being ingested by ``owner``: it
    may act on the session, and a device only while the stream is ``live`` or its own (a stream
    name freed and claimed by another key is not the creator's stream any more)."""
    if not may_read_session(access, session) or access.session_id is not None:
        return False
    if allowed(access.role, "read_sessions"):
        return True
    stream_id = str(session.provenance.get("stream", LIVE_STREAM))
    return stream_id == LIVE_STREAM or owner == access.actor


def watched_session(path: str) -> str | None:
    """The session id of a ``/ws/sessions/{id}`` path, else None."""
    prefix = "/ws/sessions/"
    rest = path[len(prefix):] if path.startswith(prefix) else ""
    return rest if rest and "/" not in rest else None


def may_watch_session(store: Store, access: Access, session_id: str) -> bool:
    """``may_read_session`` for the live frames of ``session_id`` (False for no such session)."""
    if access.session_id is None and allowed(access.role, "read_streams"):
        return True
    try:
        session = store.get_session(session_id)
    except NotFoundError:
        return False
    return may_read_session(access, session, action="read_streams")


def is_preview(owner: Access | None) -> bool:
    """Whether a stream ingested by ``owner`` (None: no ingest connection) is a preview."""
    return owner is not None and owner.session_id is None and owner.role in PREVIEW_ROLES


def preview_refusal(stream_id: str, owner: Access | None) -> str | None:
    """Why no session may be created or started on ``stream_id`` (ingested by ``owner``): it is a
    preview; None when it may be recorded (as far as this rule goes)."""
    if not is_preview(owner):
        return None
    return (f"stream {stream_id!r} is a clinician's preview (their own webcam); a preview is never "
            "recorded: record a patient's invite link or a device's stream instead")


def may_watch_stream(access: Access, owner: Access | None) -> bool:
    """Whether ``access`` may list or watch a live stream ingested by ``owner``, on top of its
    role's ``read_streams``: a preview only by the key that opened it."""
    return not is_preview(owner) or (owner is not None and owner.actor == access.actor)
