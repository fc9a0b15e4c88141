"""Which store a process opens: SQLite in the data directory (the default, nothing to run), or
PostgreSQL when a ``postgresql://`` URL is given (``--database`` / ``JOINTANGLES_DATABASE``).
The server and ``python -m service keys`` both open their store here, so with the same
``--data-dir`` and ``--database`` they reach the same one."""

from __future__ import annotations

from pathlib import Path

from service.store.postgres import PostgresStore, is_postgres_url
from service.store.sqlite import SqliteStore
from service.store.subject_key import read_key_file

__all__ = ["open_store"]


def open_store(*, data_dir: str | Path, database: str | None = None,
               subject_key_file: str | Path | None = None) -> SqliteStore | PostgresStore:
    """``PostgresStore(database)`` when ``database`` is a PostgreSQL URL, else
    ``SqliteStore(data_dir)``; ``ValueError`` for any other URL. The audit log's subject key is
    read from ``subject_key_file`` when given (it must exist), else ``<data_dir>/audit-subject.key``
    (created on first use)."""
    key = None if subject_key_file is None else read_key_file(Path(subject_key_file))
    if not database:
        return SqliteStore(data_dir, subject_key=key)
    if not is_postgres_url(database):
        scheme = database.split("://", 1)[0] if "://" in database else "no scheme"
        raise ValueError(f"database: expected a postgresql:// URL, got {scheme!r}")
    return PostgresStore(database, data_dir=data_dir, subject_key=key)
