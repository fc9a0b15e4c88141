"""The storage interface the web app uses: sessions, their frame series, summaries, API keys,
invites, the audit log and a subject's erasure. ``SqliteStore`` (``service.store.sqlite``) is
the embedded implementation (the default) and ``PostgresStore`` (``service.store.postgres``)
the same protocol on a PostgreSQL server that API replicas share (docs/store.md).

Session states, with the only transitions allowed (anything else raises ``SessionStateError``
naming the session, its state and what was expected)::

    CREATED --start_session--> RECORDING --stop_session-----> STOPPED
                                         --mark_interrupted-> INTERRUPTED

Frames are appended only while RECORDING. Times: ``created_at``/``started_at``/``ended_at``,
invite expiry and audit times are Unix seconds (UTC, the store's clock); frame times ``t`` are
the stream's capture times in seconds (``service.frames``: a monotonic clock or media time),
strictly increasing within a session. Angles are degrees, positions metres.

Secrets: ``create_api_key`` and ``create_invite`` return the plaintext token once; the store
keeps only a salted hash and never returns it again.
"""

from __future__ import annotations

import enum
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Generic, Protocol, TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from service.frames import StreamInfo

__all__ = [
    "LEASE_RENEW_S",
    "MAX_PAGE",
    "RECORDING_LEASE_S",
    "SUBJECT_RULE",
    "ApiKey",
    "AuditEntry",
    "ErasureReport",
    "FrameSeries",
    "Invite",
    "InviteScope",
    "NotFoundError",
    "Page",
    "Role",
    "SchemaVersionError",
    "Session",
    "SessionState",
    "SessionStateError",
    "Store",
    "StoreClosedError",
    "StoreError",
    "StoreUnavailableError",
    "Summary",
    "check_subject",
    "check_transition",
]

T = TypeVar("T")
F32 = NDArray[np.float32]
F64 = NDArray[np.float64]
#: The largest page ``list_sessions`` / ``list_audit`` return.
MAX_PAGE = 1000


class StoreError(Exception):
    """Base of every error the store raises on purpose."""


class NotFoundError(StoreError, LookupError):
    """No session (key, invite) with that id."""


class SessionStateError(StoreError, ValueError):
    """An operation is not allowed in the session's current state."""


class SchemaVersionError(StoreError):
    """The database's schema is newer than this software, or not a jointangles store."""


class StoreUnavailableError(StoreError):
    """A transient failure (database locked for longer than the busy timeout, disk I/O): retry."""


class StoreClosedError(StoreError):
    """The store was closed."""


class SessionState(enum.Enum):
    """Where a session is in its life (the one table of states; docs/protocol.md links here).

    ===========  ==========================================  ============================  ==========
    state        meaning                                     stored with it                next
    ===========  ==========================================  ============================  ==========
    created      made, nothing recorded yet                  -                             recording
    recording    a recorder is appending frames              ``lease_until``: the          waiting,
                                                             recording replica's lease,    stopped,
                                                             renewed with each batch and   interrupted
                                                             every ``LEASE_RENEW_S``;
                                                             ``lease_holder``: that
                                                             replica's name
    waiting      an invite's connection dropped; the same    ``resume_until``: the         recording,
                 invite may reconnect and the recording      grace's deadline (Unix s)     stopped,
                 goes on (frames appended; the gap shows                                   interrupted
                 in the frame times)
    stopped      ended by a stop, the invite's ``finish``,   ``ended_at``                  (final)
                 or the grace running out; summarised
    interrupted  the recording process died or failed       ``ended_at``, ``end_reason``  (final)
    ===========  ==========================================  ============================  ==========

    At start-up (``recover_interrupted``) a single server marks every *recording* session
    interrupted (its recorder was this process, now gone); *waiting* sessions stay waiting until
    their deadline and may be resumed by their invite, on any replica. On a store shared by
    several replicas, start-up marks interrupted only the recording sessions whose
    ``lease_until`` has passed, and every replica's periodic sweep does the same
    (``expire_leases``: a replica that died stops renewing) and stops the waiting ones whose
    ``resume_until`` has passed: both times are in the row, so any replica can decide.
    """

    CREATED = "created"
    RECORDING = "recording"
    WAITING = "waiting"
    STOPPED = "stopped"
    INTERRUPTED = "interrupted"


#: How long a recording's lease lasts past its latest renewal (``lease_until``): a killed
#: replica's recordings are marked interrupted by another replica's sweep within about this.
RECORDING_LEASE_S = 10.0
#: How often a replica renews the leases of its recordings (with or without frames).
LEASE_RENEW_S = RECORDING_LEASE_S / 4

TRANSITIONS: Mapping[SessionState, frozenset[SessionState]] = {
    SessionState.CREATED: frozenset({SessionState.RECORDING}),
    SessionState.RECORDING: frozenset({SessionState.WAITING, SessionState.STOPPED, SessionState.INTERRUPTED}),
    SessionState.WAITING: frozenset({SessionState.RECORDING, SessionState.STOPPED, SessionState.INTERRUPTED}),
    SessionState.STOPPED: frozenset(),
    SessionState.INTERRUPTED: frozenset(),
}


def check_transition(session_id: str, current: SessionState, target: SessionState) -> None:
    """Raise ``SessionStateError`` unless ``current -> target`` is an allowed transition."""
    if target not in TRANSITIONS[current]:
        allowed = [s.value for s in SessionState if target in TRANSITIONS[s]]
        raise SessionStateError(
            f"session {session_id}: cannot go to {target.value} from {current.value}; "
            f"expected the session to be {' or '.join(allowed) or 'nothing (initial state)'}")


class Role(enum.Enum):
    """What an API key may do (the web app maps roles to routes)."""

    DEVICE = "device"  # ingest frames, read its own stream
    CLINICIAN = "clinician"  # sessions, angles, exports
    ADMIN = "admin"  # keys, deletion, erasure, audit log


class InviteScope(enum.Enum):
    """What an invite token allows, always for its one session only."""

    INGEST = "ingest"  # send camera images or landmarks
    STREAM = "stream"  # read the session's own angle stream
    #: end the session (the patient's "Finish": ``{"type": "finish"}`` on the ingest connection
    #: the invite opened, so it needs ``INGEST`` too); without it only a clinician's stop, the
    #: invite's end or the grace running out ends the session
    FINISH = "finish"


@dataclass(frozen=True, slots=True)
class Session:
    """One recording session as stored. ``consent`` and ``provenance`` are JSON objects.

    ``stream`` (layout of the raw rotations) and ``channels`` (names of the angle columns) are
    set by ``start_session``. ``n_frames``, ``t_first``, ``t_last`` summarise the stored series
    (capture seconds; None while empty). ``end_reason`` says why it was interrupted.
    ``resume_until`` and ``lease_until``: see ``SessionState``.
    """

    id: str
    subject: str
    exercise: str
    notes: str
    consent: Mapping[str, Any]
    provenance: Mapping[str, Any]
    state: SessionState
    created_at: float
    started_at: float | None = None
    ended_at: float | None = None
    end_reason: str = ""
    stream: StreamInfo | None = None
    channels: tuple[str, ...] = ()
    n_frames: int = 0
    t_first: float | None = None
    t_last: float | None = None
    resume_until: float | None = None  # waiting: the deadline for the invite to reconnect
    lease_until: float | None = None  # recording: the recording replica's lease
    lease_holder: str | None = None  # recording: the replica holding the lease (its name)

    @property
    def duration_s(self) -> float:
        """Seconds from the first to the last stored frame (0 while fewer than two)."""
        return 0.0 if self.t_first is None or self.t_last is None else self.t_last - self.t_first


@dataclass(frozen=True, slots=True)
class Page(Generic[T]):
    """One page of a listing: ``items`` in order, ``total`` matches over all pages."""

    items: tuple[T, ...]
    total: int
    limit: int
    offset: int


def _array(name: str, value: Any, dtype: type[np.generic], shape: tuple[int | None, ...],
           dims: str) -> Any:
    try:
        a = np.ascontiguousarray(value, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"FrameSeries.{name}: expected numbers {dims}, got {exc}") from None
    if a.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, a.shape, strict=True)):
        want = [("?" if s is None else s) for s in shape]
        raise ValueError(f"FrameSeries.{name}: expected shape {dims} = {want}, got {list(a.shape)}")
    return a


@dataclass(frozen=True, slots=True, init=False, eq=False)
class FrameSeries:
    """A batch (or a whole session's series) of frames, in time order. Arrays are coerced to:

    ``t [n]`` float64 capture seconds, strictly increasing; ``valid [n]`` bool; ``reasons``
    ``n`` strings ("" for a valid frame); ``raw``/``filtered [n, K]`` float32 degrees (NaN where
    undefined); ``R [n, J, 3, 3]`` float32 seg2world rotations (NaN for a missing pose);
    ``root [n, 3]`` float32 metres or None; ``keypoints [n, P, 3]`` float32 image keypoints
    (x, y pixels, confidence) or None. Raises ``ValueError`` naming the field and the shape.
    """

    t: F64
    valid: NDArray[np.bool_]
    reasons: tuple[str, ...]
    raw: F32
    filtered: F32
    R: F32
    root: F32 | None
    keypoints: F32 | None

    def __init__(self, t: ArrayLike, valid: ArrayLike, reasons: Sequence[str], raw: ArrayLike,
                 filtered: ArrayLike, R: ArrayLike, root: ArrayLike | None = None,
                 keypoints: ArrayLike | None = None) -> None:
        t_arr = _array("t", t, np.float64, (None,), "[n]")
        n = len(t_arr)
        if not np.isfinite(t_arr).all():
            raise ValueError("FrameSeries.t: expected finite seconds, got NaN or inf")
        if n > 1 and not (np.diff(t_arr) > 0).all():
            i = int(np.argmin(np.diff(t_arr)))
            raise ValueError(f"FrameSeries.t: expected strictly increasing times, got t[{i + 1}] = "
                             f"{float(t_arr[i + 1])!r} after t[{i}] = {float(t_arr[i])!r}")
        valid_arr = np.asarray(valid)
        if valid_arr.dtype != np.bool_ or valid_arr.shape != (n,):
            raise ValueError(f"FrameSeries.valid: expected bool [n] = [{n}], got {valid_arr.dtype} "
                             f"{list(valid_arr.shape)}")
        reasons_t = tuple(reasons)
        if len(reasons_t) != n or not all(isinstance(r, str) for r in reasons_t):
            raise ValueError(f"FrameSeries.reasons: expected {n} strings, got {len(reasons_t)} items")
        raw_arr = _array("raw", raw, np.float32, (n, None), "[n, K]")
        values = {
            "t": t_arr, "valid": np.ascontiguousarray(valid_arr), "reasons": reasons_t, "raw": raw_arr,
            "filtered": _array("filtered", filtered, np.float32, (n, raw_arr.shape[1]), "[n, K]"),
            "R": _array("R", R, np.float32, (n, None, 3, 3), "[n, J, 3, 3]"),
            "root": None if root is None else _array("root", root, np.float32, (n, 3), "[n, 3]"),
            "keypoints": (None if keypoints is None
                          else _array("keypoints", keypoints, np.float32, (n, None, 3), "[n, P, 3]")),
        }
        for name, value in values.items():
            object.__setattr__(self, name, value)

    @property
    def n(self) -> int:
        return len(self.t)

    @property
    def n_channels(self) -> int:
        return int(self.raw.shape[1])

    @property
    def n_segments(self) -> int:
        return int(self.R.shape[1])

    @property
    def n_keypoints(self) -> int:
        return 0 if self.keypoints is None else int(self.keypoints.shape[1])

    @classmethod
    def empty(cls, n_channels: int, n_segments: int) -> FrameSeries:
        return cls(t=np.zeros(0), valid=np.zeros(0, bool), reasons=(),
                   raw=np.zeros((0, n_channels), np.float32),
                   filtered=np.zeros((0, n_channels), np.float32),
                   R=np.zeros((0, n_segments, 3, 3), np.float32))

    @classmethod
    def concat(cls, parts: Sequence[FrameSeries]) -> FrameSeries:
        """Join batches in order; a part without ``root``/``keypoints`` gets NaN there when
        another part has them."""
        if not parts:
            raise ValueError("FrameSeries.concat: expected at least one part")
        if len(parts) == 1:
            return parts[0]

        def optional(name: str) -> F32 | None:
            arrays = [getattr(p, name) for p in parts]
            have = [a for a in arrays if a is not None]
            if not have:
                return None
            tail = have[0].shape[1:]
            return np.concatenate([a if a is not None else np.full((p.n, *tail), np.nan, np.float32)
                                   for a, p in zip(arrays, parts, strict=True)])

        return cls(t=np.concatenate([p.t for p in parts]),
                   valid=np.concatenate([p.valid for p in parts]),
                   reasons=tuple(r for p in parts for r in p.reasons),
                   raw=np.concatenate([p.raw for p in parts]),
                   filtered=np.concatenate([p.filtered for p in parts]),
                   R=np.concatenate([p.R for p in parts]),
                   root=optional("root"), keypoints=optional("keypoints"))

    def window(self, start_s: float | None, end_s: float | None) -> FrameSeries:
        """The frames with ``start_s <= t <= end_s`` (either bound None: open)."""
        keep = np.ones(self.n, bool)
        if start_s is not None:
            keep &= self.t >= start_s
        if end_s is not None:
            keep &= self.t <= end_s
        if keep.all():
            return self
        return FrameSeries(t=self.t[keep], valid=self.valid[keep],
                           reasons=tuple(r for r, k in zip(self.reasons, keep, strict=True) if k),
                           raw=self.raw[keep], filtered=self.filtered[keep], R=self.R[keep],
                           root=None if self.root is None else self.root[keep],
                           keypoints=None if self.keypoints is None else self.keypoints[keep])


@dataclass(frozen=True, slots=True)
class Summary:
    """A session's summary (a JSON object) and the version of whatever computed it."""

    session_id: str
    version: str
    data: Mapping[str, Any]
    updated_at: float


@dataclass(frozen=True, slots=True)
class ApiKey:
    """An API key's public record (never its secret). ``id`` is the key's public prefix."""

    id: str
    name: str
    role: Role
    created_at: float
    revoked_at: float | None = None

    @property
    def active(self) -> bool:
        return self.revoked_at is None


@dataclass(frozen=True, slots=True)
class Invite:
    """An invite's public record: one session, what it allows, until when (Unix seconds)."""

    id: str
    session_id: str
    scopes: frozenset[InviteScope]
    created_at: float
    expires_at: float
    consumed_at: float | None = None
    revoked_at: float | None = None


@dataclass(frozen=True, slots=True)
class AuditEntry:
    """Who (``actor``, e.g. ``key:<id>``) did what (``action``, e.g. ``read``, ``export``,
    ``delete``, ``erase_subject``) to which session or subject, when (Unix seconds).
    ``subject`` is the pseudonym's keyed hash (32 hex digits of HMAC-SHA256), never the pseudonym,
    so the trail outlives the subject's erasure without identifying them."""

    id: int
    at: float
    actor: str
    action: str
    session_id: str | None
    subject: str | None
    detail: Mapping[str, Any]


@dataclass(frozen=True, slots=True)
class ErasureReport:
    """What ``erase_subject`` removed, the audit entry that records it, and whether the WAL was
    checkpointed and truncated afterwards (False: readers kept it busy; it completes later)."""

    subject: str
    session_ids: tuple[str, ...]
    n_frames: int
    audit_id: int
    wal_checkpointed: bool = True


#: What a new pseudonym may be: it fits a URL path segment, a file name and a log line as is.
SUBJECT_RULE = "expected 1-64 characters of A-Z a-z 0-9 . _ -"
_SUBJECT = re.compile(r"[A-Za-z0-9._-]{1,64}")


def check_subject(value: object) -> str:
    """A new session's pseudonym (surrounding blanks stripped); ``ValueError`` naming the rule.
    Lookups and erasure take any stored text (sessions from before the rule keep theirs)."""
    text = value.strip() if isinstance(value, str) else value
    if not isinstance(text, str) or not _SUBJECT.fullmatch(text):
        shown = type(value).__name__ if not isinstance(value, str) else repr(value[:80])
        raise ValueError(f"subject: {SUBJECT_RULE}, got {shown}")
    return text


def check_text(name: str, value: object, *, max_len: int, required: bool = False) -> str:
    """``value`` as a stripped string of at most ``max_len`` characters, no control characters
    (line breaks and tabs allowed); ``ValueError`` otherwise."""
    if not isinstance(value, str):
        raise ValueError(f"{name}: expected a string, got {type(value).__name__}")
    text = value.strip()
    if required and not text:
        raise ValueError(f"{name}: expected a non-empty string")
    if len(text) > max_len:
        raise ValueError(f"{name}: expected at most {max_len} characters, got {len(text)}")
    if any(ord(c) < 32 and c not in "\n\r\t" for c in text):
        raise ValueError(f"{name}: control characters are not allowed")
    return text


def check_holder(holder: object) -> str | None:
    """A lease holder: a replica's name (1-200 characters, no control characters), or None."""
    return None if holder is None else check_text("holder", holder, max_len=200, required=True)


def check_page(limit: int, offset: int) -> None:
    if isinstance(limit, bool) or not isinstance(limit, int) or not 1 <= limit <= MAX_PAGE:
        raise ValueError(f"limit: expected an integer 1..{MAX_PAGE}, got {limit!r}")
    if isinstance(offset, bool) or not isinstance(offset, int) or offset < 0:
        raise ValueError(f"offset: expected an integer >= 0, got {offset!r}")


def check_time(name: str, value: float | None) -> None:
    if value is not None and not (isinstance(value, int | float) and math.isfinite(value)):
        raise ValueError(f"{name}: expected Unix seconds as a finite number, got {value!r}")


class Store(Protocol):
    """What the web app needs from storage. Implementations are safe to call from several
    threads (see each one's docstring); every method may raise ``StoreUnavailableError``."""

    # -- sessions -------------------------------------------------------------------------
    def create_session(self, *, subject: str, exercise: str = "", notes: str = "",
                       consent: Mapping[str, Any], provenance: Mapping[str, Any]) -> Session:
        """A new CREATED session for the subject's pseudonym (``check_subject``: 1-64 characters
        of A-Z a-z 0-9 . _ -; ``ValueError`` naming the rule otherwise)."""
        ...

    def get_session(self, session_id: str) -> Session:
        """The session, or ``NotFoundError``."""
        ...

    def list_sessions(self, *, subject: str | None = None, exercise: str | None = None,
                      since: float | None = None, until: float | None = None,
                      state: SessionState | None = None, limit: int = 50,
                      offset: int = 0) -> Page[Session]:
        """Newest first; ``since <= created_at < until`` (Unix seconds), exact subject/exercise."""
        ...

    def start_session(self, session_id: str, *, stream: StreamInfo, channels: Sequence[str],
                      provenance: Mapping[str, Any] | None = None, holder: str | None = None) -> Session:
        """CREATED -> RECORDING, fixing the layout of its frames: ``stream.segments`` (J) and
        the angle ``channels`` (K); ``provenance``, when given, replaces the session's with
        that of the stream actually recorded (table, estimator). The lease
        (``RECORDING_LEASE_S``) is ``holder``'s (a replica's name)."""
        ...

    def stop_session(self, session_id: str, *, only_from: SessionState | None = None) -> Session:
        """RECORDING or WAITING -> STOPPED; with ``only_from``, ``SessionStateError`` unless the
        session is in that state (checked in the same transaction)."""
        ...

    def pause_session(self, session_id: str, *, resume_until: float) -> Session:
        """RECORDING -> WAITING until ``resume_until`` (Unix seconds): the invite's connection
        dropped and may come back."""
        ...

    def resume_session(self, session_id: str, *, holder: str | None = None) -> Session:
        """WAITING -> RECORDING: the invite reconnected; frames are appended after the stored ones,
        under a new lease of ``holder`` (the replica it reconnected to)."""
        ...

    def renew_leases(self, session_ids: Sequence[str], *, holder: str | None) -> set[str]:
        """Extend the lease of those of ``session_ids`` that are RECORDING under ``holder``'s lease
        to ``RECORDING_LEASE_S`` from now; returns their ids (the others ended or moved)."""
        ...

    def expire_leases(self, *, reason: str, actor: str = "recovery") -> list[Session]:
        """Mark INTERRUPTED (``reason``) every RECORDING session whose ``lease_until`` has passed,
        in one transaction (a lease renewed meanwhile is kept); returns them as they now are."""
        ...

    def mark_interrupted(self, session_id: str, *, reason: str) -> Session:
        """RECORDING or WAITING -> INTERRUPTED (the recorder died); its frames are kept."""
        ...

    def delete_session(self, session_id: str, *, actor: str) -> None:
        """Delete a session with its series, summary and invites; logged as ``delete``."""
        ...

    # -- frames ---------------------------------------------------------------------------
    def append_frames(self, session_id: str, batch: FrameSeries) -> int:
        """Commit one batch (n >= 1) durably; returns its sequence number (0, 1, ...).
        The session must be RECORDING, the layout match, and ``batch.t[0]`` follow the last
        stored frame."""
        ...

    def read_series(self, session_id: str, *, start_s: float | None = None,
                    end_s: float | None = None) -> FrameSeries:
        """The session's stored frames in time order (optionally ``start_s <= t <= end_s``)."""
        ...

    # -- summaries ------------------------------------------------------------------------
    def put_summary(self, session_id: str, data: Mapping[str, Any], *, version: str) -> Summary:
        """Set (replace) the session's summary."""
        ...

    def get_summary(self, session_id: str) -> Summary | None: ...

    # -- API keys -------------------------------------------------------------------------
    def create_api_key(self, *, name: str, role: Role) -> tuple[ApiKey, str]:
        """A new key: its record and the plaintext key, which is not kept and not shown again."""
        ...

    def list_api_keys(self) -> list[ApiKey]: ...

    def revoke_api_key(self, key_id: str) -> ApiKey:
        """Revoke (idempotent); ``NotFoundError`` for an unknown id."""
        ...

    def verify_api_key(self, key: str) -> ApiKey | None:
        """The active key's record (``.role``) or None for an unknown, malformed or revoked key."""
        ...

    # -- invites --------------------------------------------------------------------------
    def create_invite(self, session_id: str, *, ttl_s: float,
                      scopes: frozenset[InviteScope]) -> tuple[Invite, str]:
        """An invite for one session, valid for ``ttl_s`` seconds: its record and the token."""
        ...

    def verify_invite(self, token: str, *, scope: InviteScope | None = None) -> Invite | None:
        """The invite if it is known, unexpired, unconsumed, unrevoked, has ``scope`` and its
        session is CREATED or RECORDING; None otherwise. Changes nothing."""
        ...

    def consume_invite(self, token: str, *, scope: InviteScope | None = None) -> Invite | None:
        """``verify_invite`` and mark it used in one step: succeeds once per token."""
        ...

    def list_invites(self, session_id: str) -> list[Invite]:
        """The session's invites, oldest first, consumed, expired and revoked ones included (records
        only: never a token or hash); ``NotFoundError`` for an unknown session."""
        ...

    def revoke_invite(self, invite_id: str) -> None: ...

    # -- audit log and erasure ------------------------------------------------------------
    def audit(self, *, actor: str, action: str, session_id: str | None = None,
              subject: str | None = None, detail: Mapping[str, Any] | None = None) -> AuditEntry:
        """Append to the audit log (append-only: nothing deletes from it). ``subject`` is kept
        only as a keyed hash (``AuditEntry.subject``), never as the pseudonym."""
        ...

    def list_audit(self, *, actor: str | None = None, action: str | None = None,
                   session_id: str | None = None, subject: str | None = None,
                   limit: int = 100, offset: int = 0) -> Page[AuditEntry]:
        """Newest first; ``subject`` is a pseudonym, matched through its keyed hash."""
        ...

    def erase_subject(self, subject: str, *, actor: str) -> ErasureReport:
        """Delete every session of ``subject`` with series, summaries and invites, and log it,
        in one transaction; the audit log is kept (it holds only the pseudonym's keyed hash).
        Takes any stored pseudonym, also one from before ``check_subject``."""
        ...

    def close(self) -> None: ...
