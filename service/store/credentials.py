"""The SQL of the SQLite store's API keys, invites and audit log (``SqliteStore`` calls these
inside its transactions; hashing happens before the write lock is taken)."""

from __future__ import annotations

import sqlite3
from collections.abc import Mapping
from dataclasses import replace
from typing import Any

from service.store.base import (
    ApiKey,
    AuditEntry,
    Invite,
    InviteScope,
    NotFoundError,
    Page,
    Role,
    SessionState,
    SessionStateError,
    check_text,
)
from service.store.codec import dumps, dumps_object, loads_list, loads_object
from service.store.keys import NewSecret, parse_token, verify_secret

__all__ = ["INVITE_PREFIX", "KEY_PREFIX", "MAX_INVITE_TTL_S"]

KEY_PREFIX, INVITE_PREFIX = "jak", "jai"
MAX_INVITE_TTL_S = 7 * 24 * 3600.0
_OPEN_STATES = (SessionState.CREATED.value, SessionState.RECORDING.value, SessionState.WAITING.value)


def _key(row: sqlite3.Row) -> ApiKey:
    return ApiKey(row["id"], row["name"], Role(row["role"]), row["created_at"], row["revoked_at"])


def insert_api_key(conn: sqlite3.Connection, secret: NewSecret, name: str, role: Role,
                   now: float) -> ApiKey:
    conn.execute("INSERT INTO api_keys (id, name, role, kdf, salt, hash, created_at) "
                 "VALUES (?, ?, ?, ?, ?, ?, ?)",
                 (secret.id, name, role.value, secret.kdf, secret.salt, secret.hash, now))
    return ApiKey(secret.id, name, role, now)


def list_api_keys(conn: sqlite3.Connection) -> list[ApiKey]:
    rows = conn.execute("SELECT id, name, role, created_at, revoked_at FROM api_keys "
                        "ORDER BY created_at, id").fetchall()
    return [_key(r) for r in rows]


def revoke_api_key(conn: sqlite3.Connection, key_id: str, now: float) -> ApiKey:
    conn.execute("UPDATE api_keys SET revoked_at = coalesce(revoked_at, ?) WHERE id = ?", (now, key_id))
    row = conn.execute("SELECT id, name, role, created_at, revoked_at FROM api_keys WHERE id = ?",
                       (key_id,)).fetchone()
    if row is None:
        raise NotFoundError(f"no API key {key_id!r}")
    return _key(row)


def verify_api_key(conn: sqlite3.Connection, key: str) -> ApiKey | None:
    key_id = parse_token(key, KEY_PREFIX)
    if key_id is None:
        return None
    row = conn.execute("SELECT id, name, role, created_at, revoked_at, kdf, salt, hash FROM api_keys "
                       "WHERE id = ?", (key_id,)).fetchone()
    if row is None or row["revoked_at"] is not None:
        return None
    return _key(row) if verify_secret(key, row["kdf"], row["salt"], row["hash"]) else None


def _invite(row: sqlite3.Row) -> Invite:
    return Invite(row["id"], row["session_id"], frozenset(InviteScope(s) for s in loads_list(row["scopes"])),
                  row["created_at"], row["expires_at"], row["consumed_at"], row["revoked_at"])


def insert_invite(conn: sqlite3.Connection, secret: NewSecret, session_id: str, ttl_s: float,
                  scopes: frozenset[InviteScope], now: float) -> Invite:
    row = conn.execute("SELECT state FROM sessions WHERE id = ?", (session_id,)).fetchone()
    if row is None:
        raise NotFoundError(f"no session {session_id!r}")
    if row["state"] not in _OPEN_STATES:
        raise SessionStateError(f"session {session_id}: cannot invite to a {row['state']} session; "
                                f"expected created or recording")
    names = sorted(s.value for s in scopes)
    conn.execute("INSERT INTO invites (id, session_id, scopes, kdf, salt, hash, created_at, expires_at) "
                 "VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                 (secret.id, session_id, dumps("scopes", names), secret.kdf, secret.salt, secret.hash,
                  now, now + ttl_s))
    return Invite(secret.id, session_id, scopes, now, now + ttl_s)


def verify_invite(conn: sqlite3.Connection, token: str, scope: InviteScope | None,
                  now: float) -> Invite | None:
    invite_id = parse_token(token, INVITE_PREFIX)
    if invite_id is None:
        return None
    row = conn.execute("SELECT i.*, s.state FROM invites i JOIN sessions s ON s.id = i.session_id "
                       "WHERE i.id = ?", (invite_id,)).fetchone()
    if row is None or row["consumed_at"] is not None or row["revoked_at"] is not None:
        return None
    invite = _invite(row)
    if not now < invite.expires_at or row["state"] not in _OPEN_STATES:
        return None
    if scope is not None and scope not in invite.scopes:
        return None
    return invite if verify_secret(token, row["kdf"], row["salt"], row["hash"]) else None


def consume_invite(conn: sqlite3.Connection, invite: Invite, now: float) -> Invite | None:
    cur = conn.execute("UPDATE invites SET consumed_at = ? WHERE id = ? AND consumed_at IS NULL "
                       "AND revoked_at IS NULL AND expires_at > ?", (now, invite.id, now))
    return replace(invite, consumed_at=now) if cur.rowcount == 1 else None


def list_invites(conn: sqlite3.Connection, session_id: str) -> list[Invite]:
    if conn.execute("SELECT 1 FROM sessions WHERE id = ?", (session_id,)).fetchone() is None:
        raise NotFoundError(f"no session {session_id!r}")
    rows = conn.execute("SELECT id, session_id, scopes, created_at, expires_at, consumed_at, revoked_at "
                        "FROM invites WHERE session_id = ? ORDER BY created_at, id", (session_id,)).fetchall()
    return [_invite(r) for r in rows]


def revoke_invite(conn: sqlite3.Connection, invite_id: str, now: float) -> None:
    cur = conn.execute("UPDATE invites SET revoked_at = coalesce(revoked_at, ?) WHERE id = ?",
                       (now, invite_id))
    if cur.rowcount == 0:
        raise NotFoundError(f"no invite {invite_id!r}")


def insert_audit(conn: sqlite3.Connection, now: float, actor: str, action: str, session_id: str | None,
                 subject: str | None, detail: Mapping[str, Any] | None) -> AuditEntry:
    actor = check_text("actor", actor, max_len=200, required=True)
    action = check_text("action", action, max_len=100, required=True)
    text = dumps_object("detail", detail or {})
    cur = conn.execute("INSERT INTO audit_log (at, actor, action, session_id, subject, detail) "
                       "VALUES (?, ?, ?, ?, ?, ?)", (now, actor, action, session_id, subject, text))
    assert cur.lastrowid is not None
    return AuditEntry(cur.lastrowid, now, actor, action, session_id, subject, loads_object(text))


def list_audit(conn: sqlite3.Connection, where: str, args: tuple[Any, ...], limit: int,
               offset: int) -> Page[AuditEntry]:
    total = int(conn.execute(f"SELECT count(*) FROM audit_log{where}", args).fetchone()[0])
    rows = conn.execute(f"SELECT * FROM audit_log{where} ORDER BY id DESC LIMIT ? OFFSET ?",
                        (*args, limit, offset)).fetchall()
    return Page(tuple(AuditEntry(r["id"], r["at"], r["actor"], r["action"], r["session_id"], r["subject"],
                                 loads_object(r["detail"])) for r in rows), total, limit, offset)
