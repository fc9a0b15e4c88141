"""The session store: sessions, their raw and filtered angle series with the raw rotations,
summaries, API keys, invites and the audit log.

``Store`` (``base``) is the interface the web app uses; ``SqliteStore`` (``sqlite``) the
embedded implementation (one WAL-mode SQLite file in a data directory, numbered migrations, the
default), ``PostgresStore`` (``postgres``) the same on a PostgreSQL server shared by API
replicas, and ``open_store`` (``backends``) picks one from ``--data-dir`` / ``--database``;
``SessionRecorder`` (``recorder``) writes a live session in batches, ``recover_interrupted``
marks sessions whose process died; ``provenance_for`` and ``series_as_recording`` record how
angles were made and let a session be extracted again.
"""

from service.store.backends import open_store
from service.store.base import (
    ApiKey,
    AuditEntry,
    ErasureReport,
    FrameSeries,
    Invite,
    InviteScope,
    NotFoundError,
    Page,
    Role,
    SchemaVersionError,
    Session,
    SessionState,
    SessionStateError,
    Store,
    StoreClosedError,
    StoreError,
    StoreUnavailableError,
    Summary,
)
from service.store.postgres import PostgresStore
from service.store.provenance import provenance_for
from service.store.recorder import (
    RecorderError,
    RecorderState,
    RecorderStats,
    SessionRecorder,
    recover_interrupted,
)
from service.store.reextract import series_as_recording
from service.store.sqlite import SqliteStore

__all__ = [
    "ApiKey",
    "AuditEntry",
    "ErasureReport",
    "FrameSeries",
    "Invite",
    "InviteScope",
    "NotFoundError",
    "Page",
    "PostgresStore",
    "RecorderError",
    "RecorderState",
    "RecorderStats",
    "Role",
    "SchemaVersionError",
    "Session",
    "SessionRecorder",
    "SessionState",
    "SessionStateError",
    "SqliteStore",
    "Store",
    "StoreClosedError",
    "StoreError",
    "StoreUnavailableError",
    "Summary",
    "open_store",
    "provenance_for",
    "recover_interrupted",
    "series_as_recording",
]
