"""Who may read or watch which session: ``may_read_session`` and its live-stream forms.

A role allowed to read sessions (clinician, admin) reads every one; a ``device`` key reads only
the sessions it created (its provenance's ``created_by``), so a kiosk can show the summary and
exports of what it recorded and nothing else.
"""

from __future__ import annotations

from service.server.access import Access, allowed
from service.store import NotFoundError, Session, Store

__all__ = ["CREATED_BY", "may_read_session", "may_watch_session", "watched_session"]

#: The provenance key naming who created a session: the creator's ``Access.actor`` (``key:<id>``).
CREATED_BY = "created_by"


def may_read_session(access: Access, session: Session, *, action: str = "read_sessions") -> bool:
    """Whether ``access`` may read ``session``: its record, summary and exports, or with
    ``action="read_streams"`` its live frames while it records.

    A role allowed to ``action`` (clinician, admin) reads every session; a ``device`` key only
    the sessions it created (``created_by`` in the provenance equals its actor). An invite has
    its own rule (its session's stream only) and never counts as a creator; nor does a key
    without a readable id (``key:unknown``), which would not tell two keys apart.
    """
    if allowed(access.role, action):
        return True
    creator = session.provenance.get(CREATED_BY)
    return (access.role == "device" and access.session_id is None and isinstance(creator, str)
            and creator.startswith("key:") and creator != "key:unknown" and creator == access.actor)


def watched_session(path: str) -> str | None:
    """The session id of a ``/ws/sessions/{id}`` path, else None."""
    prefix = "/ws/sessions/"
    rest = path[len(prefix):] if path.startswith(prefix) else ""
    return rest if rest and "/" not in rest else None


def may_watch_session(store: Store, access: Access, session_id: str) -> bool:
    """``may_read_session`` for the live frames of ``session_id`` (False for no such session)."""
    if allowed(access.role, "read_streams"):
        return True
    try:
        session = store.get_session(session_id)
    except NotFoundError:
        return False
    return may_read_session(access, session, action="read_streams")
