"""Who may do what: API-key roles, single-use WebSocket tickets, the Origin allow-list.

- REST callers send ``Authorization: Bearer <key>`` (or ``X-API-Key: <key>``). Keys are verified
  by the store (hashed at rest) and carry one role; roles are ordered only where the brief says
  so: ``admin`` may do everything, ``clinician`` reads sessions and streams, ``device`` ingests,
  runs the camera and starts/stops sessions. A clinician may also ingest, but only a *preview*
  (``PREVIEW_ROLES``): their own webcam's landmarks, which nobody can record. A device may also
  read the sessions it created itself (``service.server.sessions.rules.may_read_session``), so
  that a kiosk can show what it recorded.
- Browsers cannot set headers on a WebSocket: they get a short-lived single-use *ticket* from
  ``POST /api/tickets`` (authenticated) and open ``/ws/...?ticket=...``. A ticket is bound to
  one path and the caller's role and expires after ``TICKET_TTL_S``.
- Every WebSocket's ``Origin`` is checked against the allow-list before ``accept()``; closing
  before accepting answers the handshake with HTTP 403.
- A patient's *invite* (``?invite=``, WebSockets only) acts as a ``device`` bound to its session.
- ``no_auth`` (development, loopback only) lets every request act as ``admin``.

``resolve_access`` is the one place a key, a ticket or an invite becomes an ``Access`` (from a
thread); ``key_access`` is its async form for a key alone, used on the event loop; ``requires`` (REST)
and ``websocket_access`` are the callers' front doors. Keys reach REST routes through FastAPI
security schemes, so the OpenAPI schema declares them. Every key check goes through
``Runtime.key_gate`` (service/server/keycache.py: scrypt in its own bounded threads, a short cache of
verified keys, a budget of failed checks per key id and client address), never on the event loop.
"""

from __future__ import annotations

import asyncio
import secrets
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Annotated, Any, Literal, Protocol

from fastapi import Depends, HTTPException, Security, WebSocket
from fastapi.security import APIKeyHeader, HTTPAuthorizationCredentials, HTTPBearer
from starlette.requests import HTTPConnection

from service.server.keycache import key_id_of
from service.server.runtime import Runtime, RuntimeDep
from service.store import InviteScope

__all__ = ["PREVIEW_ROLES", "ROLES", "Access", "KeyDep", "KeyVerifier", "Role", "TicketBook", "allowed",
           "client_address", "connection_key", "header_access", "header_key", "key_access", "key_id",
           "origin_allowed", "requires", "resolve_access", "websocket_access"]

Role = Literal["device", "clinician", "admin"]
ROLES: tuple[Role, ...] = ("device", "clinician", "admin")
TICKET_TTL_S = 30.0

#: What each role may do (an action -> the roles allowed).
PERMISSIONS: dict[str, frozenset[Role]] = {
    "read_streams": frozenset({"clinician", "admin"}),
    "read_sessions": frozenset({"clinician", "admin"}),
    "write_sessions": frozenset({"device", "clinician", "admin"}),  # create, start, stop
    "ingest": frozenset({"device", "clinician", "admin"}),  # a clinician's: a preview (PREVIEW_ROLES)
    "camera": frozenset({"device", "admin"}),
    "delete": frozenset({"admin"}),
    "admin": frozenset({"admin"}),
}

#: Roles whose ``/ws/ingest`` streams are previews: a clinician trying their own webcam sees their
#: angles come back, but nobody can record the stream and only its opener may watch it
#: (``service.server.sessions.rules.preview_refusal``, ``may_watch_stream``).
PREVIEW_ROLES: frozenset[Role] = frozenset({"clinician"})


def allowed(role: Role | None, action: str) -> bool:
    return role is not None and role in PERMISSIONS[action]


class KeyVerifier(Protocol):
    """Turns an API key into its role (None: not a valid key)."""

    def verify_key(self, key: str) -> Role | None: ...


@dataclass(frozen=True, slots=True)
class Access:
    """An authenticated caller: its role and a short id for the audit log (never the key).

    ``session_id`` is set for a patient's invite: it allows only that one session's streams;
    ``may_finish`` when that invite has the ``finish`` scope (its page may end the session).
    """

    role: Role
    actor: str
    session_id: str | None = None
    may_finish: bool = False


@dataclass(frozen=True, slots=True)
class _Ticket:
    access: Access
    path: str
    expires: float


class TicketBook:
    """Single-use, path-bound, short-lived WebSocket tickets (kept in memory). Thread-safe: tickets
    are issued in the thread pool (``POST /api/tickets``) and redeemed on the loop."""

    def __init__(self, *, ttl_s: float = TICKET_TTL_S, clock: Callable[[], float] = time.monotonic) -> None:
        self.ttl_s = ttl_s
        self._clock = clock
        self._tickets: dict[str, _Ticket] = {}
        self._lock = threading.Lock()

    def issue(self, access: Access, path: str) -> str:
        token = secrets.token_urlsafe(24)
        with self._lock:
            self._expire()
            self._tickets[token] = _Ticket(access, path, self._clock() + self.ttl_s)
        return token

    def redeem(self, token: str | None, path: str) -> Access | None:
        """The ticket's access if it is valid for ``path``; it is used up either way."""
        with self._lock:
            self._expire()
            ticket = self._tickets.pop(token, None) if token else None
        if ticket is None or ticket.path != path:
            return None
        return ticket.access

    def _expire(self) -> None:  # with the lock held
        now = self._clock()
        for token in [t for t, v in self._tickets.items() if v.expires < now]:
            del self._tickets[token]


def origin_allowed(origin: str | None, allowed_origins: Iterable[str]) -> bool:
    """A browser always sends Origin; non-browser clients (no Origin) are allowed (they need a key)."""
    return origin is None or origin in set(allowed_origins)


def key_id(key: str) -> str:
    """The public part of a key for the audit log (``jak_<id>_<secret>`` -> ``<id>``), never the secret."""
    return key_id_of(key)


def _key_access(key: str, role: Role | None) -> Access | None:
    return None if role is None else Access(role=role, actor=f"key:{key_id(key)}")


def client_address(conn: HTTPConnection) -> str:
    """The caller's address as uvicorn reports it (behind a trusted proxy: X-Forwarded-For), or ""."""
    return conn.client.host if conn.client is not None else ""


def resolve_access(rt: Runtime, *, key: str | None = None, ticket: str | None = None, path: str = "",
                   invite: str | None = None, invite_scope: InviteScope = InviteScope.STREAM,
                   client: str | None = None) -> Access | None:
    """The caller's ``Access``, or None: from an ``invite`` (checked for ``invite_scope``) if one
    is given, else a ``ticket`` (spent, and valid only for ``path``), else an API ``key`` (or
    anyone, as admin, with ``no_auth``). The first credential given decides; others are ignored.
    ``client`` (the caller's address) selects the key's or invite's failure budget (``Runtime.key_gate``).
    May query the store and wait for a key check: call it from a thread in async code."""
    if invite:
        found = rt.key_gate.call_blocking(invite, client,
                                          lambda: rt.store.verify_invite(invite, scope=invite_scope))
        return None if found is None else Access(role="device", actor=f"invite:{found.id}",
                                                 session_id=found.session_id,
                                                 may_finish=InviteScope.FINISH in found.scopes)
    if ticket:
        return rt.tickets.redeem(ticket, path)
    if rt.settings.no_auth:
        return Access(role="admin", actor="no-auth")
    if not key:
        return None
    return _key_access(key, rt.key_gate.check_blocking(key, client))


async def key_access(rt: Runtime, key: str | None, client: str | None) -> Access | None:
    """``resolve_access`` for an API key alone, from the event loop: awaits the key gate without
    blocking the loop or holding a thread of the shared pools."""
    if rt.settings.no_auth:
        return Access(role="admin", actor="no-auth")
    if not key:
        return None
    return _key_access(key, await rt.key_gate.check(key, client))


_BEARER = HTTPBearer(auto_error=False, description="an API key: `Authorization: Bearer <key>`")
_API_KEY = APIKeyHeader(name="X-API-Key", auto_error=False, description="an API key (instead of Bearer)")


def _key(bearer: HTTPAuthorizationCredentials | None, api_key: str | None) -> str | None:
    return bearer.credentials.strip() if bearer is not None else api_key


async def connection_key(conn: HTTPConnection) -> str | None:
    """The API key of an HTTP request or WebSocket handshake: ``Authorization: Bearer``, else
    ``X-API-Key`` (the security schemes' own parsing, so every route reads keys alike)."""
    return _key(await _BEARER(conn), await _API_KEY(conn))


def header_key(bearer: Annotated[HTTPAuthorizationCredentials | None, Security(_BEARER)],
               api_key: Annotated[str | None, Security(_API_KEY)]) -> str | None:
    """A FastAPI dependency: the request's API key, as ``connection_key`` (declared in OpenAPI)."""
    return _key(bearer, api_key)


KeyDep = Annotated[str | None, Depends(header_key)]


async def header_access(conn: HTTPConnection, rt: RuntimeDep, key: KeyDep) -> Access | None:
    """A FastAPI dependency: the caller's access by its key headers, or None (no valid key)."""
    return await key_access(rt, key, client_address(conn))


def requires(action: str | None) -> Any:
    """A FastAPI dependency: the caller's ``Access`` if its role may ``action`` (401 without a
    valid key, 403 for a role that may not).

    ``action`` None: any valid key; the route decides what its caller may do (for example
    ``service.server.sessions.rules.may_read_session``).
    """
    if action is not None and action not in PERMISSIONS:
        raise ValueError(f"requires: unknown action {action!r}; expected one of {sorted(PERMISSIONS)}")

    async def dependency(access: Annotated[Access | None, Depends(header_access)]) -> Access:
        if access is None:
            raise HTTPException(401, "an API key is required (Authorization: Bearer <key>)")
        if action is not None and not allowed(access.role, action):
            raise HTTPException(403, f"role {access.role!r} may not {action.replace('_', ' ')}")
        return access

    return Depends(dependency)


async def websocket_access(rt: Runtime, websocket: WebSocket, ticket: str | None, action: str, *,
                           session_id: str | None = None,
                           may_watch: Callable[[Access, str], bool] | None = None) -> Access | None:
    """The caller of a WebSocket that wants to ``action``, or None after closing it (HTTP 403
    before accept): the Origin check, then an invite (``?invite=``), a ticket or a key.

    An invite allows sending (ingest, camera) to its own session and watching only
    ``session_id``'s stream when it is the invite's session. ``may_watch(access, session_id)``
    (from a thread) may let a role that may not ``read_streams`` watch that one session's stream.
    """
    if not origin_allowed(websocket.headers.get("origin"), rt.settings.origins):
        await websocket.close(code=1008, reason="origin not allowed")
        return None
    watching = action == "read_streams"
    invite = websocket.query_params.get("invite")
    if invite:
        scope = InviteScope.STREAM if watching else InviteScope.INGEST
        access = await asyncio.to_thread(resolve_access, rt, invite=invite, invite_scope=scope,
                                         client=client_address(websocket))
        # sending (ingest, camera) goes to the invite's own session; watching must be of it
        if access is None or (watching and access.session_id != session_id):
            await websocket.close(code=1008, reason="the invite is not valid for this stream")
            return None
        return access
    if ticket:
        access = await asyncio.to_thread(resolve_access, rt, ticket=ticket, path=websocket.url.path)
    else:  # the key gate, awaited here: no thread waits while scrypt runs
        access = await key_access(rt, await connection_key(websocket), client_address(websocket))
    if access is None or not (allowed(access.role, action) or (
            watching and session_id is not None and may_watch is not None
            and await asyncio.to_thread(may_watch, access, session_id))):
        await websocket.close(code=1008, reason="a valid ticket or API key is required")
        return None
    return access
