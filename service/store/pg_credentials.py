"""The SQL of the PostgreSQL store's API keys, invites and audit log (``PostgresStore`` calls
these inside its transactions; the same rules as ``service.store.credentials`` for SQLite).
Rows come as dicts (psycopg's ``dict_row``). Hashes are checked by the caller after the
connection is back in the pool: a 40 ms scrypt must not hold a database connection."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace
from typing import Any

import psycopg
from psycopg.rows import DictRow

from service.store.base import (
    ApiKey,
    AuditEntry,
    Invite,
    InviteScope,
    NotFoundError,
    Page,
    Role,
    SessionStateError,
    check_text,
)
from service.store.codec import dumps, dumps_object, loads_list, loads_object
from service.store.credentials import _OPEN_STATES
from service.store.keys import NewSecret

__all__ = ["Conn", "api_key_row", "consume_invite", "insert_api_key", "insert_audit", "insert_invite",
           "invite_from_row", "invite_row", "list_api_keys", "list_audit", "list_invites", "revoke_api_key",
           "revoke_invite"]

Conn = psycopg.Connection[DictRow]
_KEY_COLS = "id, name, role, created_at, revoked_at"


def _key(row: DictRow) -> ApiKey:
    return ApiKey(row["id"], row["name"], Role(row["role"]), row["created_at"], row["revoked_at"])


def insert_api_key(conn: Conn, secret: NewSecret, name: str, role: Role, now: float) -> ApiKey:
    conn.execute("INSERT INTO api_keys (id, name, role, kdf, salt, hash, created_at) "
                 "VALUES (%s, %s, %s, %s, %s, %s, %s)",
                 (secret.id, name, role.value, secret.kdf, secret.salt, secret.hash, now))
    return ApiKey(secret.id, name, role, now)


def list_api_keys(conn: Conn) -> list[ApiKey]:
    rows = conn.execute(f"SELECT {_KEY_COLS} FROM api_keys ORDER BY created_at, id").fetchall()
    return [_key(r) for r in rows]


def revoke_api_key(conn: Conn, key_id: str, now: float) -> ApiKey:
    row = conn.execute(f"UPDATE api_keys SET revoked_at = coalesce(revoked_at, %s) WHERE id = %s "
                       f"RETURNING {_KEY_COLS}", (now, key_id)).fetchone()
    if row is None:
        raise NotFoundError(f"no API key {key_id!r}")
    return _key(row)


def api_key_row(conn: Conn, key_id: str) -> tuple[ApiKey, str, bytes, bytes] | None:
    """An active key's record with its kdf, salt and hash (None: unknown or revoked)."""
    row = conn.execute(f"SELECT {_KEY_COLS}, kdf, salt, hash FROM api_keys WHERE id = %s",
                       (key_id,)).fetchone()
    if row is None or row["revoked_at"] is not None:
        return None
    return _key(row), row["kdf"], bytes(row["salt"]), bytes(row["hash"])


def invite_from_row(row: DictRow) -> Invite:
    return Invite(row["id"], row["session_id"], frozenset(InviteScope(s) for s in loads_list(row["scopes"])),
                  row["created_at"], row["expires_at"], row["consumed_at"], row["revoked_at"])


def insert_invite(conn: Conn, secret: NewSecret, session_id: str, ttl_s: float,
                  scopes: frozenset[InviteScope], now: float) -> Invite:
    row = conn.execute("SELECT state FROM sessions WHERE id = %s FOR SHARE", (session_id,)).fetchone()
    if row is None:
        raise NotFoundError(f"no session {session_id!r}")
    if row["state"] not in _OPEN_STATES:
        raise SessionStateError(f"session {session_id}: cannot invite to a {row['state']} session; "
                                f"expected created or recording")
    names = sorted(s.value for s in scopes)
    conn.execute("INSERT INTO invites (id, session_id, scopes, kdf, salt, hash, created_at, expires_at) "
                 "VALUES (%s, %s, %s, %s, %s, %s, %s, %s)",
                 (secret.id, session_id, dumps("scopes", names), secret.kdf, secret.salt, secret.hash,
                  now, now + ttl_s))
    return Invite(secret.id, session_id, scopes, now, now + ttl_s)


def invite_row(conn: Conn, invite_id: str) -> DictRow | None:
    """The invite's row with its session's ``state``, or None."""
    return conn.execute("SELECT i.*, s.state FROM invites i JOIN sessions s ON s.id = i.session_id "
                        "WHERE i.id = %s", (invite_id,)).fetchone()


def consume_invite(conn: Conn, invite: Invite, now: float) -> Invite | None:
    cur = conn.execute("UPDATE invites SET consumed_at = %s WHERE id = %s AND consumed_at IS NULL "
                       "AND revoked_at IS NULL AND expires_at > %s", (now, invite.id, now))
    return replace(invite, consumed_at=now) if cur.rowcount == 1 else None


def list_invites(conn: Conn, session_id: str) -> list[Invite]:
    if conn.execute("SELECT 1 FROM sessions WHERE id = %s", (session_id,)).fetchone() is None:
        raise NotFoundError(f"no session {session_id!r}")
    rows = conn.execute("SELECT id, session_id, scopes, created_at, expires_at, consumed_at, revoked_at "
                        "FROM invites WHERE session_id = %s ORDER BY created_at, id",
                        (session_id,)).fetchall()
    return [invite_from_row(r) for r in rows]


def revoke_invite(conn: Conn, invite_id: str, now: float) -> None:
    cur = conn.execute("UPDATE invites SET revoked_at = coalesce(revoked_at, %s) WHERE id = %s",
                       (now, invite_id))
    if cur.rowcount == 0:
        raise NotFoundError(f"no invite {invite_id!r}")


def insert_audit(conn: Conn, now: float, actor: str, action: str, session_id: str | None,
                 subject: str | None, detail: Mapping[str, Any] | None) -> AuditEntry:
    actor = check_text("actor", actor, max_len=200, required=True)
    action = check_text("action", action, max_len=100, required=True)
    text = dumps_object("detail", detail or {})
    row = conn.execute("INSERT INTO audit_log (at, actor, action, session_id, subject, detail) "
                       "VALUES (%s, %s, %s, %s, %s, %s) RETURNING id",
                       (now, actor, action, session_id, subject, text)).fetchone()
    assert row is not None
    return AuditEntry(int(row["id"]), now, actor, action, session_id, subject, loads_object(text))


def list_audit(conn: Conn, where: str, args: tuple[Any, ...], limit: int, offset: int) -> Page[AuditEntry]:
    counted = conn.execute(f"SELECT count(*) AS n FROM audit_log{where}", args).fetchone()
    rows = conn.execute(f"SELECT * FROM audit_log{where} ORDER BY id DESC LIMIT %s OFFSET %s",
                        (*args, limit, offset)).fetchall()
    return Page(tuple(AuditEntry(int(r["id"]), r["at"], r["actor"], r["action"], r["session_id"],
                                 r["subject"], loads_object(r["detail"])) for r in rows),
                0 if counted is None else int(counted["n"]), limit, offset)
