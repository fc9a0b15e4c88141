"""The audit log's keyed hash of a pseudonym: ``subject_ref(key, subject)`` is 32 hex digits of
HMAC-SHA256, so the append-only log can say "the same subject" without naming them, and an
erased subject leaves no identifier behind while the key lives outside the database.

The key is 32 random bytes, kept as 64 hex digits in ``<data dir>/audit-subject.key`` (owner-only,
0600), created on first use; the same key must stay with the database (a lost key only means old
audit rows no longer match a ``subject`` query).
"""

from __future__ import annotations

import contextlib
import hashlib
import hmac
import os
import secrets
from pathlib import Path

__all__ = ["KEY_FILENAME", "REF_HEX_DIGITS", "load_or_create_key", "read_key_file", "subject_ref"]

KEY_FILENAME = "audit-subject.key"
REF_HEX_DIGITS = 32  # 128 bits of the HMAC: no collision among any clinic's pseudonyms


def subject_ref(key: bytes, subject: str) -> str:
    """The pseudonym's keyed hash as stored in audit rows (lower-case hex)."""
    return hmac.new(key, subject.encode("utf-8"), hashlib.sha256).hexdigest()[:REF_HEX_DIGITS]


def load_or_create_key(data_dir: Path) -> bytes:
    """The data directory's key, created (atomically, mode 0600) when missing; ``ValueError``
    for a file that does not hold 64 hex digits."""
    path = data_dir / KEY_FILENAME
    if not path.exists():
        tmp = data_dir / f".{KEY_FILENAME}.{os.getpid()}.{secrets.token_hex(4)}"
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        try:
            with os.fdopen(fd, "w", encoding="ascii") as f:
                f.write(secrets.token_hex(32) + "\n")
                f.flush()
                os.fsync(f.fileno())
            with contextlib.suppress(FileExistsError):  # another process made it first: use theirs
                os.link(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)
    return read_key_file(path)


def read_key_file(path: Path) -> bytes:
    """The key in an existing file of 64 hex digits (``--subject-key-file``: replicas of one
    database share it); ``ValueError`` for a missing file or another content. Never creates one:
    a mistyped path must not start a second key."""
    if not path.is_file():
        raise ValueError(f"{path}: expected the audit log's subject key file (64 hex digits), found "
                         f"no file; copy audit-subject.key from the first server's data directory")
    text = path.read_text(encoding="ascii").strip()
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) != 32:
        raise ValueError(f"{path}: expected 64 hex digits (the audit log's subject key), got {len(text)} "
                         f"characters")
    return key
