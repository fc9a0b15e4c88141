"""``RedisTickets``: WebSocket tickets in Redis, so that one replica issues and any replica redeems.

Each ticket is a key ``<prefix>ticket:<token>`` holding the caller's access and the path, with the
ticket's TTL (30 s); redeeming is one ``GETDEL``, so a ticket opens at most one socket across all
replicas even when two try it at once. A Redis restart loses the tickets not yet used (browsers
ask for a new one; docs/scaling.md). Blocking calls: the routes call them from threads.
"""

from __future__ import annotations

import json
import logging
import secrets
from typing import Any

import redis

from service.server.access import TICKET_TTL_S, Access
from service.server.bus.base import BusUnavailableError

__all__ = ["RedisTickets", "access_from", "access_to"]

log = logging.getLogger("jointangles")


def access_to(access: Access | None) -> dict[str, Any] | None:
    """``access`` as JSON-ready data (role, actor, session id; never a key)."""
    if access is None:
        return None
    return {"role": access.role, "actor": access.actor, "session_id": access.session_id,
            "may_finish": access.may_finish}


def access_from(doc: Any) -> Access | None:
    """The inverse of ``access_to``; None for anything else."""
    if not isinstance(doc, dict) or doc.get("role") not in ("admin", "clinician", "device"):
        return None
    return Access(role=doc["role"], actor=str(doc.get("actor", "")), session_id=doc.get("session_id"),
                  may_finish=doc.get("may_finish") is True)


class RedisTickets:
    """Single-use, path-bound tickets with a TTL in Redis (see module docstring)."""

    def __init__(self, client: redis.Redis, *, prefix: str, ttl_s: float = TICKET_TTL_S) -> None:
        self.client = client
        self.prefix = prefix
        self.ttl_s = ttl_s

    def issue(self, access: Access, path: str) -> str:
        token = secrets.token_urlsafe(24)
        doc = json.dumps({"access": access_to(access), "path": path})
        try:
            self.client.set(self._key(token), doc, px=int(self.ttl_s * 1000))
        except redis.RedisError as exc:
            raise BusUnavailableError(f"tickets: Redis did not answer ({type(exc).__name__}); "
                                      "try again in a moment") from None
        return token

    def redeem(self, token: str | None, path: str) -> Access | None:
        """The ticket's access if it is valid for ``path``; it is used up either way."""
        if not token:
            return None
        try:
            raw = self.client.getdel(self._key(token))
        except redis.RedisError as exc:
            log.warning("tickets: Redis did not answer (%s); the ticket was refused", type(exc).__name__)
            return None
        if raw is None:
            return None
        try:
            doc = json.loads(raw)
        except ValueError:
            return None
        if not isinstance(doc, dict) or doc.get("path") != path:
            return None
        return access_from(doc.get("access"))

    def _key(self, token: str) -> str:
        return f"{self.prefix}ticket:{token}"
