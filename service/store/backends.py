"""Which store a process opens: SQLite in the data directory (the default, nothing to run), or
PostgreSQL when a ``postgresql://`` URL is given (``--database`` / ``JOINTANGLES_DATABASE``).
The server and ``python -m service keys`` both open their store here, so with the same
``--data-dir`` and ``--database`` they reach the same one."""

from __future__ import annotations

from pathlib import Path

from service.store.postgres import PostgresStore, is_postgres_url
from service.store.sqlite import SqliteStore

__all__ = ["open_store"]


def open_store(*, data_dir: str | Path, database: str | None = None) -> SqliteStore | PostgresStore:
    """``PostgresStore(database)`` (its audit subject key in ``data_dir``) when ``database`` is a
    PostgreSQL URL, else ``SqliteStore(data_dir)``; ``ValueError`` for any other URL."""
    if not database:
        return SqliteStore(data_dir)
    if not is_postgres_url(database):
        scheme = database.split("://", 1)[0] if "://" in database else "no scheme"
        raise ValueError(f"database: expected a postgresql:// URL, got {scheme!r}")
    return PostgresStore(database, data_dir=data_dir)
