"""Numbered schema migrations for the PostgreSQL store (``service.store.postgres``).

Migrations are files ``pg_migrations/NNNN_name.sql``, numbered from 1 without gaps, never
edited once released (the same rules as the SQLite ones, ``service.store.migrate``); each
file runs as one script (the server splits it, so dollar-quoted function bodies stay whole).
``migrate`` applies every migration newer than the schema's version in ONE transaction, each
with its row in ``schema_version``: PostgreSQL's DDL is
transactional, so a failing migration leaves the schema exactly as it was. An advisory lock
(per schema) serialises replicas that start at the same time. A schema newer than this
software is refused (``SchemaVersionError``), and so is one with tables but no
``schema_version`` (not a jointangles store).

The store lives in the connection's current schema (``search_path``; ``public`` by default).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import psycopg
from psycopg.rows import tuple_row

from service.store.base import SchemaVersionError
from service.store.migrate import Migration

__all__ = ["PG_MIGRATIONS_DIR", "current_version", "load_pg_migrations", "migrate"]

PG_MIGRATIONS_DIR = Path(__file__).resolve().parent / "pg_migrations"
_NAME = re.compile(r"^(\d{4})_([a-z0-9_]+)\.sql$")


def load_pg_migrations(directory: Path = PG_MIGRATIONS_DIR) -> list[Migration]:
    """The PostgreSQL migrations, in order, each one script; ``ValueError`` for a bad name, a gap
    or an empty file."""
    found: list[Migration] = []
    for path in sorted(directory.glob("*.sql")):
        m = _NAME.match(path.name)
        if m is None:
            raise ValueError(f"{path}: expected a migration named NNNN_name.sql (lower case)")
        text = path.read_text(encoding="utf-8").strip()
        if not text:
            raise ValueError(f"{path}: expected SQL statements, got an empty file")
        found.append(Migration(int(m.group(1)), m.group(2), (text,)))
    for i, mig in enumerate(found, start=1):
        if mig.version != i:
            raise ValueError(f"{directory}: expected migration {i:04d} next, found {mig.version:04d} "
                             f"({mig.name}); migrations are numbered 0001, 0002, ... without gaps")
    return found


def current_version(conn: psycopg.Connection[Any], *, doc: str = "database") -> int:
    """The schema's version (0: an empty schema); ``SchemaVersionError`` for foreign tables."""
    cur = conn.cursor(row_factory=tuple_row)
    names = {str(r[0]) for r in cur.execute(
        "SELECT table_name FROM information_schema.tables WHERE table_schema = current_schema()")}
    if "schema_version" not in names:
        if names:
            raise SchemaVersionError(f"{doc}: not a jointangles store (tables {sorted(names)} but no "
                                     f"schema_version); expected an empty or a jointangles database")
        return 0
    row = cur.execute("SELECT max(version) FROM schema_version").fetchone()
    return 0 if row is None or row[0] is None else int(row[0])


def migrate(conn: psycopg.Connection[Any], migrations: list[Migration], *,
            doc: str = "database", now: float = 0.0) -> list[int]:
    """Bring the schema up to the newest migration in one transaction; returns the versions
    applied (empty when it was current). ``conn`` must be idle (autocommit or not)."""
    latest = migrations[-1].version if migrations else 0
    with conn.transaction():
        schema = conn.cursor(row_factory=tuple_row).execute("SELECT current_schema()").fetchone()
        if schema is None or schema[0] is None:
            raise SchemaVersionError(f"{doc}: no schema to create the store in (the search_path names "
                                     f"none that exists); create it or fix the search_path")
        conn.execute("SELECT pg_advisory_xact_lock(hashtext('jointangles.migrate.' || current_schema()))")
        version = current_version(conn, doc=doc)
        if version > latest:
            raise SchemaVersionError(
                f"{doc}: schema version {version} is newer than this software knows (up to {latest}); "
                f"upgrade jointangles, or use another database")
        if version == 0:
            conn.execute("CREATE TABLE schema_version (version integer PRIMARY KEY, name text NOT NULL, "
                         "applied_at double precision NOT NULL)")
        applied: list[int] = []
        for mig in migrations[version:]:
            for statement in mig.statements:
                conn.execute(statement)  # no parameters: sent as written, several statements allowed
            conn.execute("INSERT INTO schema_version (version, name, applied_at) VALUES (%s, %s, %s)",
                         (mig.version, mig.name, now))
            applied.append(mig.version)
    return applied
