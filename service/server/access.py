"""Who may do what: API-key roles, single-use WebSocket tickets, the Origin allow-list.

- REST callers send ``Authorization: Bearer <key>`` (or ``X-API-Key: <key>``). Keys are verified
  by the store (hashed at rest) and carry one role; roles are ordered only where the brief says
  so: ``admin`` may do everything, ``clinician`` reads sessions and streams, ``device`` ingests,
  runs the camera and starts/stops sessions. A device may also read the sessions it created
  itself (``service.server.sessions.routes.may_read_session``), so that a kiosk can show what it recorded.
- Browsers cannot set headers on a WebSocket: they get a short-lived single-use *ticket* from
  ``POST /api/tickets`` (authenticated) and open ``/ws/...?ticket=...``. A ticket is bound to
  one path and the caller's role and expires after ``TICKET_TTL_S``.
- Every WebSocket's ``Origin`` is checked against the allow-list before ``accept()``; closing
  before accepting answers the handshake with HTTP 403.
- ``no_auth`` (development, loopback only) lets every request act as ``admin``.
"""

from __future__ import annotations

import secrets
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Annotated, Any, Literal, Protocol

from fastapi import Depends, Header, HTTPException, Request

__all__ = ["ROLES", "Access", "KeyVerifier", "Role", "TicketBook", "access_from", "allowed", "key_id",
           "origin_allowed", "requires"]

Role = Literal["device", "clinician", "admin"]
ROLES: tuple[Role, ...] = ("device", "clinician", "admin")
TICKET_TTL_S = 30.0

#: What each role may do (an action -> the roles allowed).
PERMISSIONS: dict[str, frozenset[Role]] = {
    "read_streams": frozenset({"clinician", "admin"}),
    "read_sessions": frozenset({"clinician", "admin"}),
    "write_sessions": frozenset({"device", "clinician", "admin"}),  # create, start, stop
    "ingest": frozenset({"device", "admin"}),
    "camera": frozenset({"device", "admin"}),
    "delete": frozenset({"admin"}),
    "admin": frozenset({"admin"}),
}


def allowed(role: Role | None, action: str) -> bool:
    return role is not None and role in PERMISSIONS[action]


class KeyVerifier(Protocol):
    def verify_key(self, key: str) -> Role | None: ...


@dataclass(frozen=True, slots=True)
class Access:
    """An authenticated caller: its role and a short id for the audit log (never the key).

    ``session_id`` is set for a patient's invite: it allows only that one session's streams.
    """

    role: Role
    actor: str
    session_id: str | None = None


@dataclass(frozen=True, slots=True)
class _Ticket:
    access: Access
    path: str
    expires: float


class TicketBook:
    """Single-use, path-bound, short-lived WebSocket tickets (kept in memory)."""

    def __init__(self, *, ttl_s: float = TICKET_TTL_S, clock: Callable[[], float] = time.monotonic) -> None:
        self.ttl_s = ttl_s
        self._clock = clock
        self._tickets: dict[str, _Ticket] = {}

    def issue(self, access: Access, path: str) -> str:
        self._expire()
        token = secrets.token_urlsafe(24)
        self._tickets[token] = _Ticket(access, path, self._clock() + self.ttl_s)
        return token

    def redeem(self, token: str | None, path: str) -> Access | None:
        """The ticket's access if it is valid for ``path``; it is used up either way."""
        self._expire()
        ticket = self._tickets.pop(token, None) if token else None
        if ticket is None or ticket.path != path:
            return None
        return ticket.access

    def _expire(self) -> None:
        now = self._clock()
        for token in [t for t, v in self._tickets.items() if v.expires < now]:
            del self._tickets[token]


def origin_allowed(origin: str | None, allowed_origins: Iterable[str]) -> bool:
    """A browser always sends Origin; non-browser clients (no Origin) are allowed (they need a key)."""
    return origin is None or origin in set(allowed_origins)


def _key_from(authorization: str | None, x_api_key: str | None) -> str | None:
    if authorization and authorization.lower().startswith("bearer "):
        return authorization[7:].strip()
    return x_api_key


def key_id(key: str) -> str:
    """The public part of a key for the audit log (``jak_<id>_<secret>`` -> ``<id>``), never the secret."""
    parts = key.split("_")
    return parts[1] if len(parts) >= 3 else "unknown"


def access_from(rt: Any, authorization: str | None, x_api_key: str | None) -> Access | None:
    """The caller's access from its key headers (``rt``: the app's runtime), or None."""
    if rt.settings.no_auth:
        return Access(role="admin", actor="no-auth")
    key = _key_from(authorization, x_api_key)
    if not key:
        return None
    role: Role | None = rt.keys.verify_key(key)
    return None if role is None else Access(role=role, actor=f"key:{key_id(key)}")


def requires(action: str | None) -> Any:
    """A FastAPI dependency: the caller's ``Access`` if its role may ``action`` (else 401/403).

    ``action`` None: any valid key; the route decides what its caller may do (for example
    ``service.server.sessions.routes.may_read_session``).
    """
    if action is not None and action not in PERMISSIONS:
        raise ValueError(f"requires: unknown action {action!r}; expected one of {sorted(PERMISSIONS)}")

    def dependency(request: Request, authorization: Annotated[str | None, Header()] = None,
                   x_api_key: Annotated[str | None, Header()] = None) -> Access:
        access = access_from(request.app.state.runtime, authorization, x_api_key)
        if access is None:
            raise HTTPException(401, "an API key is required (Authorization: Bearer <key>)")
        if action is not None and not allowed(access.role, action):
            raise HTTPException(403, f"role {access.role!r} may not {action.replace('_', ' ')}")
        return access

    return Depends(dependency)
