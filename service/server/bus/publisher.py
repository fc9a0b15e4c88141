"""``Publisher``: a replica's messages to Redis (``PUBLISH``), written as they come, in order.

``send(channel, message)`` never waits. While the connection is up and not backed up, it writes
the ``PUBLISH`` to the socket there and then, as ``Broadcaster.publish`` does for an idle local
viewer: a frame waits for no task. (It used to be queued for a writer task woken by an event,
which then wrote through redis-py's ``send_packed_command``, whose ``asyncio.wait_for`` makes a
task per write on Python 3.11: three trips through the event loop's ready queue per batch, each
as long as everything else the replica's loop had to do, which was most of what the hop added
on a busy replica; see docs/scaling.md.)

The connection runs with ``CLIENT REPLY OFF``: Redis writes no reply per ``PUBLISH`` (the number
of receivers, which nobody needs), so neither Redis nor this replica wakes for one. Liveness is
a task of its own instead: every ``ping_s`` it writes ``CLIENT REPLY ON``, ``PING``, ``CLIENT
REPLY OFF`` in one write (no ``PUBLISH`` can come between, the loop is single-threaded) and
reads the two replies; one that takes ``socket_timeout`` (the client's, 2 s in ``RedisBus``,
else ``REPLY_TIMEOUT_S``), an error reply to ``CLIENT REPLY ON`` or a closed connection ends the
connection, so a dead Redis is noticed within ``ping_s`` plus ``socket_timeout`` (an error reply
to the ``PING``, from an ACL that refuses it, is an answer: Redis is there). With replies off an
error reply to a ``PUBLISH`` (an ACL that refuses the command or the channel) would go unseen,
so each connection first publishes an empty message on ``check_channel`` with replies on and
fails like an outage when that is refused. A Redis or ACL that refuses ``CLIENT REPLY`` itself
leaves replies on: a task then reads every reply, as before (``replies_off=False`` asks for
that).

After a loop turn's first direct write, a callback at the start of the next turn calls
``os.sched_yield()`` (``yield_core``): the replica offers its core to what its writes woke (Redis
and, through it, another replica's relay, where they share the core) once the turn that wrote
is done, instead of going on with the next turn's ready work first. Where the core is shared,
the woken Redis otherwise waited for the replica to block or for its scheduler slice to end
(the frame reached Redis 1.1-1.3 ms, p50, after this replica's own viewer had it; 0.8-0.9 ms
with the yield, bench/replicas.py at 50 streams of 30 Hz, A, B and Redis on one core); where nothing
else waits for the core, the call returns at once: one system call per loop turn that published.
It yields only between turns, never within one: a yield after each write got the frame to the
other replica's viewer within 0.1 ms (p50) but made every later frame of the ingest pump's round
wait for Redis and the relay: from a patient's send to its viewer 2-3 ms more at the median and
8-16 ms at the p99 (docs/scaling.md).

Messages go to the outbox instead while there is no connection, or while the socket's write
buffer holds more than ``WRITE_BUFFER_MAX`` bytes (Redis reads slower than the replica writes);
the writer task writes the outbox in batches once the buffer drains, and direct writes resume
when the outbox is empty, so one connection keeps the order of every channel's messages. When
Redis does not answer, what is queued is dropped and counted (viewers on other replicas see a
gap, never a backlog), the failure is reported once (``on_failed``) and the connection is made
again every ``retry_s``.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
from collections import deque
from collections.abc import Callable

import redis
import redis.asyncio as aioredis
from redis.asyncio.connection import AbstractConnection

__all__ = ["OUTBOX_MAX", "REPLY_TIMEOUT_S", "WRITE_BUFFER_MAX", "Publisher"]

OUTBOX_MAX = 20_000  # messages waiting for Redis (all streams); the oldest go first when it is full
BATCH = 500  # messages per write at most
PING_S = 1.0  # with replies off, Redis is asked for a PONG this often (the liveness check)
REPLY_TIMEOUT_S = 2.0  # a reply's longest wait where the client sets no socket_timeout
RETRY_S = 0.5  # after a failure, the next connection is tried this much later
WRITE_BUFFER_MAX = 256 * 1024  # bytes in the socket's user-space buffer before messages queue instead


class Publisher:
    """See the module docstring; ``published`` counts messages written, ``dropped`` those lost."""

    def __init__(self, *, on_failed: Callable[[BaseException], None], on_recovered: Callable[[], None],
                 outbox_max: int = OUTBOX_MAX, retry_s: float = RETRY_S,
                 write_buffer_max: int = WRITE_BUFFER_MAX, ping_s: float = PING_S,
                 check_channel: str | None = None, replies_off: bool = True, yield_core: bool = True) -> None:
        self.outbox: deque[tuple[str, bytes]] = deque(maxlen=outbox_max)
        self.on_failed, self.on_recovered = on_failed, on_recovered
        self.retry_s = retry_s
        self.write_buffer_max = write_buffer_max
        self.ping_s, self.check_channel, self.replies_off = ping_s, check_channel, replies_off
        self.quiet = False  # the current connection runs with CLIENT REPLY OFF
        self.pings = 0  # liveness checks answered
        self.published = self.dropped = 0
        self.direct = 0  # of ``published``: written by ``send`` itself
        self._conn: AbstractConnection | None = None  # the connection ``send`` may write to
        self._writer: asyncio.StreamWriter | None = None
        self._wake = asyncio.Event()  # something queued, or the reply reader ended
        self._replies_due = asyncio.Event()  # something written whose reply is not read yet
        self._unanswered = 0
        self._headers: dict[str, bytes] = {}
        self.yield_core = yield_core and hasattr(os, "sched_yield")  # not on Windows
        self._yield_due = False  # a callback to yield the core is scheduled
        self.yields = 0  # times the core was offered (os.sched_yield) after a turn that wrote

    @property
    def unanswered(self) -> int:
        """Messages written whose reply has not been read yet."""
        return self._unanswered

    def send(self, channel: str, message: bytes) -> None:
        """Write ``message`` to ``channel`` now, or queue it (never waits; when the outbox is full,
        its oldest message is dropped)."""
        writer, conn = self._writer, self._conn
        if (writer is not None and conn is not None and not self.outbox
                and not writer.transport.is_closing()
                and writer.transport.get_write_buffer_size() <= self.write_buffer_max):
            writer.writelines(self._packed(channel, message))
            self._written(1)
            self.direct += 1
            if self.yield_core and not self._yield_due:
                self._yield_due = True
                asyncio.get_running_loop().call_soon(self._yield)
            return
        if len(self.outbox) == self.outbox.maxlen:
            self.dropped += 1
        self.outbox.append((channel, message))
        self._wake.set()

    def _yield(self) -> None:
        """The turn that wrote is over: let what the writes woke have the core first."""
        self._yield_due = False
        self.yields += 1
        os.sched_yield()

    def _packed(self, channel: str, message: bytes) -> tuple[bytes, bytes, bytes, bytes]:
        """``PUBLISH channel message`` as RESP, in four pieces (``writelines`` joins them once)."""
        return self._header(channel), b"$%d\r\n" % len(message), message, b"\r\n"

    def _header(self, channel: str) -> bytes:
        """``PUBLISH channel`` as RESP, the message's length and bytes to follow: what
        ``pack_command`` writes, made once per channel (``pack_command`` cost more than the rest
        of a frame's way to the socket; bench/redis_publish.py)."""
        header = self._headers.get(channel)
        if header is None:
            if len(self._headers) >= OUTBOX_MAX:  # channels of streams long gone
                self._headers.clear()
            name = channel.encode()
            header = self._headers[channel] = b"*3\r\n$7\r\nPUBLISH\r\n$%d\r\n%s\r\n" % (len(name), name)
        return header

    def _written(self, n: int) -> None:
        self.published += n
        if not self.quiet:
            self._unanswered += n
            self._replies_due.set()

    async def run(self, client: aioredis.Redis) -> None:
        """Write to Redis for ever (cancel the task to stop), on connections made from
        ``client``'s settings (address, credentials, TLS, timeouts)."""
        while True:
            conn: AbstractConnection = client.connection_pool.make_connection()  # type: ignore[no-untyped-call]
            if conn.socket_timeout is None:  # else a silent Redis is waited for for ever
                conn.socket_timeout = REPLY_TIMEOUT_S
            try:
                await conn.connect()  # type: ignore[no-untyped-call]
                await self._serve(conn)
            except (redis.RedisError, OSError) as exc:  # TimeoutError is an OSError
                self.dropped += len(self.outbox)  # a gap, not a backlog
                self.outbox.clear()
                self.on_failed(exc)
                await asyncio.sleep(self.retry_s)
            finally:
                self._conn = self._writer = None
                self._unanswered, self.quiet = 0, False
                with contextlib.suppress(Exception):
                    await conn.disconnect(nowait=True)

    async def _serve(self, conn: AbstractConnection) -> None:
        writer = conn._writer  # what send_packed_command writes to; set by connect()
        if writer is None:
            raise redis.ConnectionError("connected without a stream")
        # drain() waits while the buffer is above this, until it is down to a quarter of it
        writer.transport.set_write_buffer_limits(high=self.write_buffer_max)
        self.quiet = await self._handshake(conn, writer)
        check = self._keepalive(conn, writer) if self.quiet else self._read_replies(conn)
        reader = asyncio.create_task(check, name="redis publish liveness")
        self.on_recovered()
        try:
            while True:
                if reader.done():
                    reader.result()  # its error
                    raise redis.ConnectionError("the reply reader stopped")
                if writer.transport.is_closing():
                    raise redis.ConnectionError("the connection closed")
                if not self.outbox:
                    self._conn, self._writer = conn, writer  # send writes directly from now on
                    self._wake.clear()
                    await self._wake.wait()
                    continue
                if writer.transport.get_write_buffer_size() > self.write_buffer_max:
                    async with asyncio.timeout(conn.socket_timeout):
                        await writer.drain()
                    continue
                n = min(len(self.outbox), BATCH)
                batch = [self.outbox.popleft() for _ in range(n)]
                writer.writelines([part for c, m in batch for part in self._packed(c, m)])
                self._written(n)
                await asyncio.sleep(0)  # the rest of the loop's work, then the next batch
        finally:
            self._conn = self._writer = None
            reader.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await reader

    async def _handshake(self, conn: AbstractConnection, writer: asyncio.StreamWriter) -> bool:
        """Check that ``PUBLISH`` is allowed (with replies on) and turn replies off where Redis
        lets this client; True when they are off."""
        commands: list[tuple[str, ...]] = []
        if self.check_channel is not None:
            commands.append(("PUBLISH", self.check_channel, ""))
        if self.replies_off:
            commands.append(("CLIENT", "REPLY", "ON"))  # +OK, or an error where CLIENT is refused
        if not commands:
            return False
        writer.writelines(conn.pack_commands(commands))
        if self.check_channel is not None:
            await conn.read_response()  # raises ResponseError (a RedisError) when refused
        if not self.replies_off:
            return False
        try:
            await conn.read_response()
        except redis.ResponseError:
            return False  # replies stay on, each one read by _read_replies
        writer.writelines(conn.pack_command("CLIENT", "REPLY", "OFF"))  # no reply to it
        return True

    async def _keepalive(self, conn: AbstractConnection, writer: asyncio.StreamWriter) -> None:
        ping = b"".join(conn.pack_commands([("CLIENT", "REPLY", "ON"), ("PING",),
                                            ("CLIENT", "REPLY", "OFF")]))
        try:
            while True:
                await asyncio.sleep(self.ping_s)
                if writer.transport.is_closing():
                    raise redis.ConnectionError("the connection closed")
                writer.write(ping)  # one write: no PUBLISH between, so exactly these two replies
                await conn.read_response()  # +OK; raises on the socket timeout, an error, a closed socket
                with contextlib.suppress(redis.ResponseError):  # an ACL that refuses PING: answered too
                    await conn.read_response()  # +PONG
                self.pings += 1
        finally:
            self._wake.set()  # the writer notices

    async def _read_replies(self, conn: AbstractConnection) -> None:
        try:
            while True:
                while self._unanswered == 0:
                    self._replies_due.clear()
                    await self._replies_due.wait()
                await conn.read_response()  # raises on an error reply, the socket timeout, a closed socket
                self._unanswered -= 1
        finally:
            self._wake.set()  # the writer notices
