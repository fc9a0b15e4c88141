"""The connections of ``WS /ws/ingest`` and ``WS /ws/camera``: their limits (``IngestConfig``), one
``Link`` each (who, which stream, counters), the ``IngestHub`` that admits and registers them
(``app.state.ingest``; routes get it with ``HubDep``) and ``run_link``, which runs one.

Everything a connection sends goes through one queue and one sender task (latest wins, the
broadcaster's rules), so a client that does not read never blocks the server. A refused
connection gets an ``error`` (seq null) and a close: 1008 for a refused hello or access, 1009
for a message over the size limit, 1013 when at capacity or too slow, 1011 when a task failed.

A refused frame's ``error`` is never dropped by that latest-wins rule: ``reject`` sends it ahead
of the queued frames (``Subscriber.tell``) and the receive loop awaits ``delivered`` before reading
the next message, so a client that sends a burst of bad frames is answered for every one (and is
slowed to the pace at which it reads), even while the ingest pump publishes its angle frames.

A running connection follows its grant (``service.server.grants``, kind ``INGEST``): ``run_link``
registers the key (a ticket carries its key's) or invite that opened it in ``Runtime.grants`` and
unregisters it when the connection ends. A revoked key, an expired or revoked invite ends it
within a second: an ``error`` (seq null) with the reason, then 1008. Its stream then ends as any
closed connection's does (``IngestHub.unregister``).

One connection per invite: a new one with the same invite takes over (``IngestHub.register``
closes the old one with an ``error`` and 1008 "taken over by another connection"; after a network
drop the old socket is often still half-open) and the invite's recording goes on on the new
connection. A closed invite connection leaves its session waiting for a reconnection
(``service.server.sessions.recording``: ``GRACE_S``, ``SessionState.WAITING``), unless the client
sent ``{"type": "finish"}`` first.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
import logging
import secrets
from collections import deque
from collections.abc import Callable, Coroutine
from dataclasses import dataclass, field
from typing import Annotated, Any

import numpy as np
from fastapi import Depends, WebSocket
from starlette.requests import HTTPConnection

from core.tables import Table
from service.frames import StreamInfo
from service.server.access import Access, websocket_access
from service.server.broadcast import CLOSE_TRY_AGAIN, Broadcaster, Subscriber, websocket_send
from service.server.bus import BusUnavailableError
from service.server.grants import INGEST, Grant
from service.server.ingest.headroom import Headroom, HeadroomConfig
from service.server.ingest.hello import HelloError
from service.server.ingest.pump import FramePump, Slot
from service.server.live import LiveStream, StreamExtractor
from service.server.protocol import PROTOCOL_VERSION, hello_message
from service.server.runtime import LIVE_STREAM, Runtime
from service.server.sessions.recording import request_finish

__all__ = ["CLOSE_SERVER_ERROR", "CLOSE_TAKEN_OVER", "CLOSE_TOO_BIG", "TAKEN_OVER", "HubDep",
           "IngestConfig", "IngestHub", "Link", "Outcome", "delivered", "error_message", "finish",
           "get_hub", "is_finish", "link_for", "ready_message", "receive_hello", "receive_message", "refuse",
           "reject", "run_link", "stream_extractor"]

log = logging.getLogger("jointangles.ingest")

CLOSE_TOO_BIG = 1009  # a message over the size limit
CLOSE_SERVER_ERROR = 1011
CLOSE_TAKEN_OVER = 1008  # another connection with the same invite replaced this one
TAKEN_OVER = "taken over by another connection"
DELIVERY_TIMEOUT_S = 10.0  # ``delivered`` gives up after this (the sender closes a stuck client sooner)
_AUTO_ID_TRIES = 10  # new ids tried replica-wide before a connection is refused


@dataclass(frozen=True, slots=True)
class IngestConfig:
    """Limits of the ingest and camera endpoints (the service's settings may fill them).

    ``max_message_bytes`` applies to every ingest message, hello included; ``max_camera_bytes``
    to every camera message. ``max_ingest_streams`` is a hard cap; below it a new ingest stream is
    admitted while the replica has headroom (``headroom``: ``ingest.headroom``), the first
    ``min_ingest_streams`` unless that many streams at their measured price fill the core
    (``Headroom.own_verdict``). uvicorn's own ``ws_max_size`` must be at least the larger of the
    two (``ws_max_size`` below): uvicorn closes a bigger message itself, with 1009, before the
    application sees it.
    """

    max_message_bytes: int = 64 * 1024
    max_camera_bytes: int = 1024 * 1024
    max_ingest_streams: int = 512
    min_ingest_streams: int = 8
    headroom: HeadroomConfig = field(default_factory=HeadroomConfig)
    max_segments: int = 256
    ack_interval_s: float = 1.0
    hello_timeout_s: float = 10.0

    def __post_init__(self) -> None:
        if self.max_message_bytes < 1024 or self.max_camera_bytes < 1024:
            raise ValueError("IngestConfig: message limits must be at least 1024 bytes")
        if self.max_ingest_streams < 0 or self.min_ingest_streams < 0 or self.max_segments < 1:
            raise ValueError("IngestConfig: max_ingest_streams, min_ingest_streams >= 0 and "
                             "max_segments >= 1 expected")
        if not (self.ack_interval_s > 0 and self.hello_timeout_s > 0):
            raise ValueError("IngestConfig: ack_interval_s and hello_timeout_s must be > 0")

    @property
    def ws_max_size(self) -> int:
        """The smallest uvicorn ``ws_max_size`` that leaves these limits to the application."""
        return max(self.max_message_bytes, self.max_camera_bytes)


@dataclass(slots=True)
class Link:
    """One ingest or camera connection: who (``access``), which stream, its counters.

    ``session`` is the session an invite binds the connection to (``Access.session_id`` when the
    access check sets one): the hook for recording a patient's own stream.
    """

    kind: str
    stream_id: str
    access: Access
    session: str | None = None
    received: int = 0  # messages after the hello
    accepted: int = 0
    rejected: int = 0
    repaired: int = 0  # ingest: near-rotations re-orthonormalised
    dropped: int = 0  # camera: frames replaced while the estimator was busy
    processed: int = 0  # camera: frames estimated
    last_error: str = ""
    taken_over: bool = False  # another connection with the same invite replaced this one
    close: Callable[[int, str], None] | None = None  # set by ``run_link``: end the connection
    slot: Slot | None = None  # ingest: its place in the hub's ``FramePump`` (skipped frames)
    handle_s: deque[float] = field(default_factory=lambda: deque(maxlen=600))  # server time per frame
    estimate_s: deque[float] = field(default_factory=lambda: deque(maxlen=60))  # camera only

    def counters(self) -> dict[str, Any]:
        doc: dict[str, Any] = {"type": "ack", "frames": self.accepted, "rejected": self.rejected}
        if self.kind != "camera":
            doc["repaired"] = self.repaired
            doc["skipped"] = 0 if self.slot is None else self.slot.skipped
        else:
            doc |= {"processed": self.processed, "dropped": self.dropped,
                    "estimate_ms": None if not self.estimate_s else
                    round(float(np.median(np.asarray(self.estimate_s))) * 1e3, 2)}
        return doc


class IngestHub:
    """The endpoints' shared state (``app.state.ingest``): limits, links, the camera slots."""

    def __init__(self, runtime: Runtime, config: IngestConfig | None = None) -> None:
        self.runtime = runtime
        self.config = config or IngestConfig()
        self.links: dict[str, Link] = {}  # stream id -> connection
        self.camera_active = 0  # camera slots taken (held until the estimator is closed)
        self.pump = FramePump()  # latest-wins, batched processing of the ingest streams' frames
        # admission prices a stream by the pump's time per frame and reads how long frames wait
        self.headroom = Headroom(self.config.headroom, work_clock=self.pump.work_s,
                                 wait_probe=self.pump.longest_wait_s, round_probe=self.pump.rounds_in,
                                 steady_work_clock=self.pump.steady_work_s,
                                 steady_streams_clock=self.pump.steady_streams_s)
        self.skipped_closed = 0  # frames skipped on ingest connections that have closed
        self._ids = itertools.count(1)
        self._claiming: set[str] = set()  # ids whose replica-wide claim is being awaited
        # hooks for the app: a patient's invite records its own session on the new stream
        self.on_register: Callable[[Link, LiveStream], None] | None = None
        self.on_unregister: Callable[[Link, LiveStream], None] | None = None

    async def authorize(self, websocket: WebSocket, ticket: str | None, action: str) -> Access | None:
        """The caller's access for ``action`` ("ingest", "camera"), or None after closing the socket
        (``service.server.access.websocket_access``: a ticket, an invite or a key)."""
        return await websocket_access(self.runtime, websocket, ticket, action)

    @property
    def max_camera_streams(self) -> int:
        return self.runtime.settings.max_camera_streams

    def ingest_count(self) -> int:
        return sum(1 for link in self.links.values() if link.kind != "camera")

    def admission(self) -> str | None:
        """Why a new ingest stream is refused now (1013, "at capacity"), or None to admit it: the
        hard cap, then, beyond ``min_ingest_streams``, the replica's measured headroom; below it
        only the streams' own measured price (``Headroom.own_verdict``)."""
        cfg, count = self.config, self.ingest_count()
        self.headroom.config = cfg.headroom  # the config may have been replaced since
        self.headroom.start()
        if count >= cfg.max_ingest_streams:
            return f"ingest streams are at capacity ({cfg.max_ingest_streams}); try again later"
        if count < cfg.min_ingest_streams:
            return self.headroom.own_verdict(count)
        return self.headroom.verdict(count)

    async def claim(self, name: str | None, prefix: str) -> str:
        """A free stream id: ``name`` when it is free (HelloError 1013 when not), else prefix-n
        (with ``--redis`` prefix-<8 hex digits>: replicas' counters would collide); claimed
        replica-wide (``StreamBus.claim``: taken on another replica is taken, and Redis not
        answering refuses it, 1013). Register the stream without awaiting anything after this
        returns: the id is reserved here only while the claim is awaited."""
        bus = self.runtime.bus
        for _ in range(_AUTO_ID_TRIES):
            sid = self._free_id(name, prefix)
            self._claiming.add(sid)
            try:
                holder = await bus.claim(sid)
            except BusUnavailableError as exc:
                raise HelloError(str(exc), CLOSE_TRY_AGAIN) from None
            finally:
                self._claiming.discard(sid)
            if holder is None:
                return sid
            if name is not None:
                raise HelloError(f"stream id {name!r} is taken (live on replica {holder}); try again later "
                                 f"or choose another name", CLOSE_TRY_AGAIN)
        raise HelloError(f"no free {prefix} stream id after {_AUTO_ID_TRIES} tries; try again later",
                         CLOSE_TRY_AGAIN)

    def _free_id(self, name: str | None, prefix: str) -> str:
        """``name`` when no stream here has it (HelloError 1013 when one has), else the next prefix-n."""
        taken = self.runtime.streams.keys() | self._claiming
        if name is not None:
            if name in taken or name == LIVE_STREAM:
                raise HelloError(f"stream id {name!r} is taken (already live); try again later or choose "
                                 f"another name", CLOSE_TRY_AGAIN)
            return name
        while True:
            sid = f"{prefix}-{secrets.token_hex(4) if self.runtime.bus.shared else next(self._ids)}"
            if sid not in taken:
                return sid

    def register(self, link: Link, stream: LiveStream) -> None:
        """Add the stream; an invite's other connection (ingest or camera) is taken over: closed
        with 1008, its recording going on on this one (``invite_stream_started``)."""
        if link.session is not None and link.access.actor.startswith("invite:"):
            for old in list(self.links.values()):
                if old.access.actor == link.access.actor and not old.taken_over:
                    log.info("%s %s: taken over by %s", old.kind, old.stream_id, link.stream_id)
                    old.taken_over = True
                    if old.close is not None:
                        old.close(CLOSE_TAKEN_OVER, TAKEN_OVER)
        self.runtime.streams[link.stream_id] = stream
        self.links[link.stream_id] = link
        if self.on_register is not None:
            self.on_register(link, stream)

    def unregister(self, link: Link, stream: LiveStream) -> None:
        """Remove the stream (if it is still this one), free its id and tell its viewers it ended."""
        if self.runtime.streams.get(link.stream_id) is stream:
            del self.runtime.streams[link.stream_id]
            self.runtime.bus.unclaim(link.stream_id)
        if self.links.get(link.stream_id) is link:
            del self.links[link.stream_id]
        if link.slot is not None:
            self.pump.close(link.slot)
            self.skipped_closed += link.slot.skipped
        if self.on_unregister is not None:
            self.on_unregister(link, stream)
        reason = f"the {_endpoint(link)} connection closed"
        stream.broadcaster.announce(json.dumps({"type": "end", "stream": link.stream_id, "reason": reason}))
        stream.broadcaster.end(reason)


def _endpoint(link: Link) -> str:
    return "camera" if link.kind == "camera" else "ingest"


def link_for(kind: str, stream_id: str, access: Access) -> Link:
    """A connection's ``Link``, bound to the invite's session when its access carries one."""
    return Link(kind=kind, stream_id=stream_id, access=access, session=getattr(access, "session_id", None))


def is_finish(text: str) -> bool:
    """Whether a text message is ``{"type": "finish"}`` (an invite ends its session)."""
    if len(text) > 256:
        return False
    try:
        doc = json.loads(text)
    except (ValueError, RecursionError):
        return False
    return isinstance(doc, dict) and doc.get("type") == "finish"


def finish(rt: Runtime, link: Link) -> str | None:
    """The patient's "Finish" (``{"type": "finish"}``): None when it ended the link's session
    (the caller closes with 1000), else why not, for an ``error`` to the sender. Only an invite
    with the ``finish`` scope may end its session (``Access.may_finish``)."""
    if link.session is not None and not getattr(link.access, "may_finish", False):
        return ("finish: this link may not end the session (its invite has no 'finish' scope); "
                "the clinician ends it")
    if request_finish(rt, link.session):
        return None
    return "finish: nothing is recorded on this connection (an invite's, from its 1st frame)"


def error_message(seq: int | None, reason: str) -> str:
    return json.dumps({"type": "error", "seq": seq, "reason": reason})


def reject(link: Link, sub: Subscriber, seq: int, reason: str) -> str:
    """Count a refused frame and send its ``error`` to the client ahead of the angle frames, never
    dropped (``Subscriber.tell``); returns the message (the receive loop awaits ``delivered`` for
    it before reading on, so that a client sending bad frames is slowed to its own pace)."""
    link.rejected += 1
    link.last_error = reason
    message = error_message(seq, reason)
    sub.tell(message)
    return message


async def delivered(sub: Subscriber, message: bytes | str, timeout_s: float = DELIVERY_TIMEOUT_S) -> None:
    """Return once ``message`` has left ``sub``'s queue (taken by its sender), the subscriber is
    closed or ended, or after ``timeout_s``. Polls from the next loop turn to every 10 ms."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    delay = 0.0
    while any(queued is message for queued in sub.urgent):
        if sub.closed_reason or sub.ended or loop.time() > deadline:
            return
        await asyncio.sleep(delay)
        delay = min(0.01, 2 * delay or 0.0005)


async def refuse(websocket: WebSocket, code: int, reason: str) -> None:
    """Send an ``error`` (seq null) and close with ``code`` (the reason cut to what fits)."""
    with contextlib.suppress(Exception):
        await websocket.send_text(error_message(None, reason))
        await websocket.close(code=code, reason=_close_reason(reason))


def _close_reason(reason: str) -> str:
    return reason.encode()[:123].decode(errors="ignore")  # a close frame carries <= 123 bytes


def stream_extractor(rt: Runtime, table: str | None = None) -> StreamExtractor:
    """The extractor of an ingest or camera stream: the service's filter, the stream's table."""
    return StreamExtractor(filter=rt.settings.filter_spec(), table=table)


def ready_message(setup_kind: str, stream: LiveStream, info: StreamInfo, table: Table,
                  limit: int, ack_interval_s: float, *, method: str | None = None,
                  method_reason: str | None = None, notice: str | None = None) -> str:
    """``ready``: the stream id, its channels and table as a viewer's hello gives them, limits;
    for landmarks, ``method`` ("fit" or "rig") and ``method_reason``; ``notice`` joins the
    table's ``warning`` (or is it)."""
    hello = json.loads(hello_message(stream_id=stream.id, info=info, table=table, channels=table.channels,
                                     filter=None, nominal_rate_hz=None))
    doc = {"type": "ready", "protocol": PROTOCOL_VERSION, "stream": stream.id, "kind": setup_kind,
           "channels": hello["channels"], "table": hello["table"], "estimator": info.estimator,
           "max_message_bytes": limit, "ack_interval_s": ack_interval_s}
    if method is not None:
        doc |= {"method": method, "method_reason": method_reason}
    warnings = [w for w in (hello.get("warning"), notice) if w]
    if warnings:
        doc["warning"] = "; ".join(warnings)
    return json.dumps(doc)


Outcome = tuple[int, str] | None  # how the receive loop wants the connection closed (None: it closed)


async def receive_message(websocket: WebSocket, limit: int) -> bytes | str | tuple[int, str] | None:
    """The next message; None when the client closed; ``(1009, reason)`` when it is too big."""
    message = await websocket.receive()
    if message["type"] == "websocket.disconnect":
        return None
    data: bytes | None = message.get("bytes")
    text: str | None = message.get("text")
    payload: bytes | str = data if data is not None else (text or "")
    size = len(payload) if isinstance(payload, bytes) else len(payload.encode())
    if size > limit:
        return (CLOSE_TOO_BIG, f"message of {size} bytes exceeds the {limit}-byte limit")
    return payload


async def run_link(websocket: WebSocket, link: Link, sub: Subscriber, broadcaster: Broadcaster,
                   receive_loop: Callable[[], Coroutine[Any, Any, Outcome]], ack_interval_s: float,
                   background: tuple[Callable[[], Coroutine[Any, Any, None]], ...] = (), *,
                   hub: IngestHub) -> None:
    """Run a connection: its receive loop, one sender for ``sub``, the acks and ``background``;
    close as the receive loop says (1013 when the client is too slow, 1011 when a task failed),
    or with an ``error`` and 1008 when its grant ends (``hub.runtime.grants``)."""
    rt = hub.runtime
    revoked: asyncio.Future[tuple[int, str]] = asyncio.get_running_loop().create_future()

    def end(code: int, reason: str) -> None:
        if not revoked.done():
            revoked.set_result((code, reason))

    grant = rt.grants.open(link.access.actor, end, session_id=link.session, kind=INGEST,
                           expires_at=await invite_expiry(rt, websocket, link.access))
    link.close = end
    if link.taken_over:  # replaced before it ran
        end(CLOSE_TAKEN_OVER, TAKEN_OVER)
    try:
        await _recheck(rt, grant)
        await _run_link(websocket, link, sub, broadcaster, receive_loop, ack_interval_s, background, revoked)
    finally:
        rt.grants.close(grant)
        if revoked.done() and not link.taken_over:  # a revoked or expired invite cannot resume:
            request_finish(rt, link.session)  # its session ends with the connection


async def _recheck(rt: Runtime, grant: Grant) -> None:
    """Registered first, checked once after (as a viewer's grant is, service/server/streams.py): a
    revocation that landed since the handshake's check found no grant to end, e.g. a ticket of a
    key revoked on another replica redeemed here. A store that does not answer leaves it to the
    periodic re-check."""
    try:
        verdict = await asyncio.to_thread(rt.grants.recheck, grant, rt.store, rt.recordings)
    except Exception as exc:  # the store is down for a moment
        log.warning("grants: the check of a new connection failed (%s); the re-check will do it", exc)
        return
    if verdict is not None:
        grant.end(*verdict)


async def _run_link(websocket: WebSocket, link: Link, sub: Subscriber, broadcaster: Broadcaster,
                    receive_loop: Callable[[], Coroutine[Any, Any, Outcome]], ack_interval_s: float,
                    background: tuple[Callable[[], Coroutine[Any, Any, None]], ...],
                    revoked: asyncio.Future[tuple[int, str]]) -> None:

    async def acks() -> None:
        last: dict[str, Any] = {}
        while True:
            await asyncio.sleep(ack_interval_s)
            doc = link.counters()
            if doc != last and link.received:
                sub.offer(json.dumps(doc))
                last = doc

    sender = asyncio.create_task(broadcaster.send_loop(sub, websocket_send(websocket)),
                                 name=f"send {link.stream_id}")
    acker = asyncio.create_task(acks(), name=f"ack {link.stream_id}")
    receiver = asyncio.create_task(receive_loop(), name=f"receive {link.stream_id}")
    extra = [asyncio.create_task(fn(), name=f"{link.kind} {link.stream_id}") for fn in background]
    close: tuple[int, str] | None = None
    by_grant = False
    try:
        waiting: set[asyncio.Future[Any]] = {sender, receiver, revoked, *extra}
        done, _ = await asyncio.wait(waiting, return_when=asyncio.FIRST_COMPLETED)
        failed = [t for t in done if t is not sender and t is not revoked and t.exception() is not None]
        if revoked in done:
            close, by_grant = revoked.result(), True
        elif failed:
            log.error("%s %s: a task failed", link.kind, link.stream_id, exc_info=failed[0].exception())
            close = (CLOSE_SERVER_ERROR, "internal error")
        elif receiver in done:
            close = receiver.result()
        elif sub.closed_reason:
            close = (CLOSE_TRY_AGAIN, sub.closed_reason)
    finally:
        for task in (receiver, acker, sender, *extra):
            await Broadcaster.cancel(task)
    if by_grant and close is not None:
        log.info("%s %s: closing: %s", link.kind, link.stream_id, close[1])
        # the sender is gone: say why ourselves; a client that stopped reading is not waited on
        with contextlib.suppress(Exception):
            await asyncio.wait_for(websocket.send_text(error_message(None, close[1])), timeout=1.0)
    if close is not None:
        with contextlib.suppress(Exception):
            reason = _close_reason(close[1])
            await asyncio.wait_for(websocket.close(code=close[0], reason=reason), timeout=1.0)


async def invite_expiry(rt: Runtime, websocket: WebSocket, access: Access) -> float | None:
    """An invite's expiry (Unix seconds) for its grant; None for keys and tickets. The invite was
    verified at the handshake: this reads its record once more (in a thread, as the viewers' do)."""
    token = websocket.query_params.get("invite")
    if not token or not access.actor.startswith("invite:"):
        return None
    found = await asyncio.to_thread(rt.store.verify_invite, token)
    return 0.0 if found is None else found.expires_at  # gone meanwhile: ends at the next re-check


async def receive_hello(websocket: WebSocket, cfg: IngestConfig, limit: int) -> str | None:
    """The hello's text (None: the client left); ``HelloError`` for a late, big or binary one."""
    try:
        message = await asyncio.wait_for(receive_message(websocket, limit), cfg.hello_timeout_s)
    except TimeoutError:
        raise HelloError(f"no hello within {cfg.hello_timeout_s:g} s") from None
    if message is None:
        return None
    if isinstance(message, tuple):
        raise HelloError(message[1], message[0])
    if isinstance(message, bytes):
        raise HelloError("hello: the first message must be the JSON hello, as a text message")
    return message


def get_hub(conn: HTTPConnection) -> IngestHub:
    """The app's ingest hub (a FastAPI dependency for the ingest and camera routes)."""
    hub: IngestHub = conn.app.state.ingest
    return hub


HubDep = Annotated[IngestHub, Depends(get_hub)]
