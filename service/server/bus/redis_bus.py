"""``RedisBus``: live streams and tickets shared by API replicas through Redis (docs/scaling.md).

Keys and channels, all under the deployment's prefix (``--redis-prefix``, default ``jointangles:``):

- ``stream:<shared id>``: the registry entry of a live stream (JSON: replica, frames, clients,
  rate, owner, hello), written by the replica that holds the stream every ``heartbeat_s`` with a
  TTL of ``ttl_s``, so a dead replica's streams disappear within ``ttl_s``;
- ``frames:<shared id>``: a pub/sub channel carrying each of the stream's frames once (msgpack),
  its hellos and its end (service/server/bus/codec.py), whatever the number of viewers;
- ``ticket:<token>``: a WebSocket ticket (service/server/bus/redis_tickets.py);
- ``claim:<shared id>``: which replica holds a stream id (service/server/bus/claims.py);
- ``revocations`` (pub/sub): revoked keys and invites, ended sessions (service/server/bus/revocations.py).

One publisher (service/server/bus/publisher.py) writes the frames of all local streams as they
come, in order, on a connection of its own, without waiting for the replies to earlier ones; one
subscriber connection relays the channels of the remote streams that have viewers here into a
local ``Broadcaster`` each. When Redis does not answer, frames are dropped (viewers see a gap),
the registry and the subscriber retry with a backoff, and nothing else of the replica stops.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import time
from typing import TYPE_CHECKING, Any

import hiredis
import redis
import redis.asyncio as aioredis
from redis.asyncio.connection import AbstractConnection
from redis.asyncio.retry import Retry as AsyncRetry
from redis.backoff import NoBackoff
from redis.retry import Retry

from service.server.broadcast import Broadcaster
from service.server.bus.base import BusUnavailableError, OwnerOf, StreamEntry, Tickets, Watched
from service.server.bus.claims import RedisClaims
from service.server.bus.codec import END, FRAME, HELLO, frame_json, renamed_hello
from service.server.bus.publisher import Publisher
from service.server.bus.redis_tickets import RedisTickets, access_from, access_to
from service.server.bus.revocations import RedisRevocations
from service.server.protocol import EncodedFrame, same_layout
from service.server.runtime import LIVE_STREAM

if TYPE_CHECKING:
    from service.server.access import Access
    from service.server.grants import Revocations
    from service.server.live import LiveStream

__all__ = ["HEARTBEAT_S", "REGISTRY_TTL_S", "RedisBus"]

log = logging.getLogger("jointangles")

REGISTRY_TTL_S = 5.0  # a registry entry lives this long without a heartbeat
HEARTBEAT_S = 1.5  # how often a replica rewrites its entries
_WATCH_S = 0.5  # the subscriber connection's liveness is looked at this often
_HEALTH_S = 5.0  # a PING on the subscriber connection after this long without a word from Redis
_TIMEOUT_S = 2.0  # socket and connect timeout of every Redis call


def _nobody(_: str) -> Access | None:
    return None


class _Outlet:
    """A local stream's way to Redis (one of ``LiveStream.outlets``): each frame and hello once."""

    def __init__(self, bus: RedisBus, shared_id: str) -> None:
        self.bus = bus
        self.shared_id = shared_id
        self.channel = bus.channel(shared_id)

    def frame(self, encoded: EncodedFrame) -> None:
        self.bus.send(self.channel, FRAME + encoded.msgpack)

    def hello(self, hello: str) -> None:
        self.bus.send(self.channel, HELLO + renamed_hello(hello, self.shared_id).encode())
        self.bus._beat.set()  # the registry's hello (what a new relay starts from) now, not in 1.5 s


class RedisBus:
    """Streams and tickets shared through the Redis at ``url`` (see module docstring)."""

    def __init__(self, url: str, *, prefix: str, replica: str, ttl_s: float = REGISTRY_TTL_S,
                 heartbeat_s: float = HEARTBEAT_S) -> None:
        if heartbeat_s >= ttl_s:
            raise ValueError(f"heartbeat_s ({heartbeat_s}) must be below ttl_s ({ttl_s})")
        self.url, self.prefix, self.replica = url, prefix, replica
        self.ttl_s, self.heartbeat_s = ttl_s, heartbeat_s
        sync = redis.Redis.from_url(url, socket_timeout=_TIMEOUT_S, socket_connect_timeout=_TIMEOUT_S,
                                    retry=Retry(NoBackoff(), 0))
        self._tickets = RedisTickets(sync, prefix=prefix)
        self.tickets: Tickets = self._tickets
        self.owner_of: OwnerOf = _nobody
        self.claims = RedisClaims(prefix=prefix, replica=replica, ttl_s=ttl_s, renew_s=heartbeat_s)
        self._revocations = RedisRevocations(prefix=prefix, replica=replica)
        self.revocations: Revocations = self._revocations
        self._client: aioredis.Redis | None = None  # made in start(): it belongs to the server's loop
        self._streams: dict[str, LiveStream] = {}
        self._outlets: dict[str, _Outlet] = {}  # by local stream id
        self._withdrawn: set[str] = set()  # shared ids to delete at the next heartbeat
        self._relays: dict[str, Watched] = {}  # remote streams with viewers here, by shared id
        self._missing_since: dict[str, float] = {}
        self._publisher = Publisher(on_failed=lambda exc: self._failed("publish", exc),
                                    on_recovered=lambda: self._recovered("publish"),
                                    check_channel=self.channel(".publish-check"))
        self._beat, self._resubscribe = asyncio.Event(), asyncio.Event()
        self._tasks: list[asyncio.Task[None]] = []
        self._down: dict[str, str] = {}  # part (publish, registry, relay) -> what failed
        self.relayed = 0
        self.unreadable = 0  # relayed messages dropped because they could not be read (a bad hello, ...)
        self._relay_rx = 0.0  # loop time of the subscriber connection's last read
        self._relay_answered = False  # the current subscriber connection has had a reply
        self._relay_pinging = False  # its last command is a PING (an error reply then answers it)

    # -- the StreamBus interface ---------------------------------------------------------------

    @property
    def shared(self) -> bool:
        return True

    async def start(self, streams: dict[str, LiveStream]) -> None:
        # health checks: a subscriber that only reads would not notice a vanished host otherwise
        self._client = aioredis.Redis.from_url(self.url, socket_timeout=_TIMEOUT_S,
                                               socket_connect_timeout=_TIMEOUT_S,
                                               retry=AsyncRetry(NoBackoff(), 0), health_check_interval=5)
        self._streams = streams
        for sid, stream in list(streams.items()):
            self.attach(sid, stream)
        try:
            await self._client.ping()
        except (redis.RedisError, OSError) as exc:  # serve anyway; the loops retry
            self._failed("registry", exc)
        self.claims.start(self._client, lambda: {self.shared_id(s) for s in self._streams})
        with contextlib.suppress(BusUnavailableError):  # this replica's own stream's id is its own
            if (holder := await self.claims.claim(self.shared_id(LIVE_STREAM), keep=True)) is not None:
                log.warning("redis: %r is claimed by replica %r: is --instance %r used twice?",
                            self.shared_id(LIVE_STREAM), holder, self.replica)
        self._revocations.start(self._client)
        for name, loop in (("publish", self._publish_loop), ("registry", self._heartbeat_loop),
                           ("relay", self._relay_loop)):
            self._tasks.append(asyncio.create_task(loop(), name=f"redis {name}"))

    async def close(self) -> None:
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        self._tasks.clear()
        await self._revocations.close()
        await self.claims.close()
        if self._client is not None:
            with contextlib.suppress(redis.RedisError, OSError, TimeoutError):
                await asyncio.wait_for(self._goodbye(), timeout=1.0)
            with contextlib.suppress(redis.RedisError, OSError):
                await self._client.aclose()
        self._tickets.client.close()

    async def _goodbye(self) -> None:
        """This replica's streams leave the registry now, not at their TTL, and their viewers on
        other replicas are told they ended (a replica that is stopped, not killed)."""
        assert self._client is not None
        if not self._outlets:
            return
        pipe = self._client.pipeline(transaction=False)
        for outlet in self._outlets.values():
            pipe.publish(outlet.channel, END + f"replica {self.replica!r} stopped".encode())
            pipe.delete(self._key(outlet.shared_id))
        await pipe.execute()

    def attach(self, stream_id: str, stream: LiveStream) -> None:
        if stream_id in self._outlets:
            return
        outlet = _Outlet(self, self.shared_id(stream_id))
        self._outlets[stream_id] = outlet
        stream.outlets.append(outlet)
        if stream.hello is not None:
            outlet.hello(stream.hello)
        self._withdrawn.discard(outlet.shared_id)
        self._beat.set()  # listed at once, not at the next heartbeat

    def detach(self, stream_id: str, stream: LiveStream) -> None:
        outlet = self._outlets.pop(stream_id, None)
        if outlet is None:
            return
        if outlet in stream.outlets:
            stream.outlets.remove(outlet)
        self.send(outlet.channel, END + f"stream {outlet.shared_id!r} ended".encode())
        self._withdrawn.add(outlet.shared_id)
        self._beat.set()

    async def claim(self, stream_id: str) -> str | None:
        return await self.claims.claim(self.shared_id(stream_id))

    def unclaim(self, stream_id: str) -> None:
        self.claims.unclaim(self.shared_id(stream_id))

    def shared_id(self, stream_id: str) -> str:
        return f"{LIVE_STREAM}-{self.replica}" if stream_id == LIVE_STREAM else stream_id

    def local_id(self, shared_id: str) -> str | None:
        return LIVE_STREAM if shared_id == self.shared_id(LIVE_STREAM) else shared_id

    async def remote_entries(self) -> list[StreamEntry]:
        if self._client is None:
            return []
        try:
            keys = [k async for k in self._client.scan_iter(match=self._key("*"), count=500)]
            raws = await self._client.mget(keys) if keys else []
        except (redis.RedisError, OSError) as exc:
            self._failed("registry", exc)
            return []
        entries = [_entry(raw) for raw in raws if raw is not None]
        return sorted((e for e in entries if e is not None and e.replica != self.replica), key=lambda e: e.id)

    async def watch(self, shared_id: str) -> Watched | None:
        watched = self._relays.get(shared_id)
        if watched is None:
            entry = await self._lookup(shared_id)
            if entry is None or entry.replica == self.replica:
                return None
            watched = self._relays.get(shared_id)  # another viewer may have started it meanwhile
            if watched is None:
                watched = Watched(id=shared_id, owner=entry.owner, hello=entry.hello,
                                  broadcaster=Broadcaster())
                self._relays[shared_id] = watched
                self._resubscribe.set()
        watched.viewers += 1
        return watched

    def release(self, watched: Watched) -> None:
        watched.viewers -= 1
        if watched.viewers <= 0 and self._relays.get(watched.id) is watched:
            del self._relays[watched.id]
            self._missing_since.pop(watched.id, None)
            self._resubscribe.set()

    def health(self) -> dict[str, Any]:
        return {"kind": "redis", "replica": self.replica, "up": not self._down, "down": dict(self._down),
                "published": self._publisher.published, "dropped": self._publisher.dropped,
                "relayed": self.relayed, "unreadable": self.unreadable, "relays": len(self._relays),
                "outbox": len(self._publisher.outbox),
                "claims": len(self.claims.held),
                "revocations": self._revocations.health()}

    # -- names -----------------------------------------------------------------------------------

    def channel(self, shared_id: str) -> str:
        return f"{self.prefix}frames:{shared_id}"

    def _key(self, shared_id: str) -> str:
        return f"{self.prefix}stream:{shared_id}"

    # -- publishing ------------------------------------------------------------------------------

    def send(self, channel: str, message: bytes) -> None:
        """Publish ``message`` on ``channel`` now, or queue it (never waits; see ``Publisher``)."""
        self._publisher.send(channel, message)

    async def _publish_loop(self) -> None:
        assert self._client is not None
        await self._publisher.run(self._client)

    # -- the registry ----------------------------------------------------------------------------

    async def _heartbeat_loop(self) -> None:
        while True:
            try:
                await self._beat_once()
                self._recovered("registry")
            except (redis.RedisError, OSError) as exc:
                self._failed("registry", exc)
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._beat.wait(), timeout=self.heartbeat_s)
            self._beat.clear()

    async def _beat_once(self) -> None:
        """Write this replica's entries, delete the withdrawn ones, look up the relayed ones."""
        assert self._client is not None
        for sid, stream in list(self._streams.items()):
            self.attach(sid, stream)  # one the table's hook did not see (never expected)
        withdrawn, self._withdrawn = self._withdrawn, set()
        relayed = list(self._relays)
        pipe = self._client.pipeline(transaction=False)
        for shared_id in withdrawn:
            pipe.delete(self._key(shared_id))
        ttl_ms = int(self.ttl_s * 1000)
        for sid, stream in list(self._streams.items()):
            shared_id = self.shared_id(sid)
            pipe.set(self._key(shared_id), json.dumps(self._entry_of(sid, stream)), px=ttl_ms)
        for shared_id in relayed:
            pipe.exists(self._key(shared_id))
        try:
            results = await pipe.execute()
        except BaseException:
            self._withdrawn |= withdrawn - {self.shared_id(s) for s in self._streams}
            raise
        self._check_relays(relayed, results[len(results) - len(relayed):])

    def _entry_of(self, sid: str, stream: LiveStream) -> dict[str, Any]:
        shared_id = self.shared_id(sid)
        return {"id": shared_id, "replica": self.replica, "frames": stream.frames_in,
                "clients": len(stream.broadcaster.subscribers), "rate_hz": stream.nominal_rate_hz,
                "ready": stream.hello is not None, "owner": access_to(self.owner_of(sid)),
                "hello": None if stream.hello is None else renamed_hello(stream.hello, shared_id)}

    def _check_relays(self, relayed: list[str], exists: list[Any]) -> None:
        """End the relays whose entry has been missing for the TTL: their replica is gone. (A Redis
        restart loses every entry until the next heartbeat, so one missing look is not enough.)"""
        now = time.monotonic()
        for shared_id, found in zip(relayed, exists, strict=True):
            if found:
                self._missing_since.pop(shared_id, None)
                continue
            since = self._missing_since.setdefault(shared_id, now)
            if now - since >= self.ttl_s:
                self._end_relay(shared_id, f"stream {shared_id!r} is no longer live (its replica stopped)")

    async def _lookup(self, shared_id: str) -> StreamEntry | None:
        if self._client is None:
            return None
        try:
            raw = await self._client.get(self._key(shared_id))
        except (redis.RedisError, OSError) as exc:
            self._failed("registry", exc)
            return None
        return None if raw is None else _entry(raw)

    # -- relaying --------------------------------------------------------------------------------

    async def _relay_loop(self) -> None:
        """Keep one subscriber connection, subscribed to the channels of the relayed streams, while
        there are any, and deliver their messages; a new one after a failure, with a backoff."""
        assert self._client is not None
        backoff = 0.2
        while True:
            if not self._relays:
                self._resubscribe.clear()
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self._resubscribe.wait(), timeout=1.0)
                continue
            conn: AbstractConnection = self._client.connection_pool.make_connection()  # type: ignore[no-untyped-call]
            self._relay_answered = False
            try:
                await conn.connect()  # type: ignore[no-untyped-call]
                await self._relay(conn)
            except (redis.RedisError, OSError) as exc:
                self._failed("relay", exc)
                backoff = 0.2 if self._relay_answered else min(backoff * 2, 2.0)
                await asyncio.sleep(backoff)
            finally:
                with contextlib.suppress(Exception):
                    await conn.disconnect(nowait=True)

    async def _relay(self, conn: AbstractConnection) -> None:
        """Read ``conn`` and deliver what it brings until nothing is wanted any more. The socket is
        read as it comes (one read for whatever has arrived) and parsed by hiredis, many messages a
        read when B is behind: no per-message timeout, task or parser call of redis-py's
        ``PubSub.get_message``. Subscriptions and liveness are ``_relay_watch``'s."""
        reader, writer = conn._reader, conn._writer  # set by connect()
        if reader is None or writer is None:
            raise redis.ConnectionError("connected without a stream")
        loop = asyncio.get_running_loop()
        self._relay_rx, self._relay_pinging = loop.time(), False
        watch = asyncio.create_task(self._relay_watch(conn, writer), name="redis relay watch")
        parser = hiredis.Reader()
        try:
            while True:
                try:
                    data = await reader.read(1 << 16)
                except OSError as exc:
                    if watch.done():
                        break
                    raise redis.ConnectionError(f"reading the subscription: {exc}") from exc
                if not data:
                    if watch.done():
                        break
                    raise redis.ConnectionError("Redis closed the subscriber connection")
                self._relay_rx = loop.time()
                parser.feed(data)
                try:
                    while (reply := parser.gets()) is not False:
                        self._on_reply(reply)
                except hiredis.ProtocolError as exc:
                    raise redis.ConnectionError(f"unreadable reply: {exc}") from exc
            watch.result()  # its error, or None: nothing is wanted any more
        finally:
            watch.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await watch

    async def _relay_watch(self, conn: AbstractConnection, writer: asyncio.StreamWriter) -> None:
        """Subscribe to the wanted channels as they change, PING after ``health_s`` without a
        word from Redis and end the connection when the answer takes ``socket_timeout`` (or when
        nothing is wanted any more: then without an error)."""
        loop = asyncio.get_running_loop()
        subscribed: set[str] = set()
        pinged: float | None = None
        timeout = conn.socket_timeout or _TIMEOUT_S
        try:
            while True:
                wanted = {self.channel(s) for s in self._relays}
                if not wanted:
                    return
                if wanted - subscribed:
                    writer.writelines(conn.pack_command("SUBSCRIBE", *sorted(wanted - subscribed)))
                    self._relay_pinging = False
                if subscribed - wanted:
                    writer.writelines(conn.pack_command("UNSUBSCRIBE", *sorted(subscribed - wanted)))
                    self._relay_pinging = False
                subscribed = wanted
                self._resubscribe.clear()
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(_WATCH_S):
                        await self._resubscribe.wait()
                now = loop.time()
                if pinged is not None and self._relay_rx >= pinged:
                    pinged = None  # answered (or anything else came, which shows it is alive)
                if pinged is not None and now - pinged > timeout:
                    raise redis.TimeoutError(f"no answer to PING within {timeout} s")
                if pinged is None and now - self._relay_rx > _HEALTH_S:
                    writer.writelines(conn.pack_command("PING"))
                    pinged, self._relay_pinging = now, True
        finally:
            writer.transport.abort()  # the reader wakes and sees this task done

    def _on_reply(self, reply: Any) -> None:
        """One reply on the subscriber connection: a message, a (un)subscribe confirmation, a pong."""
        if isinstance(reply, hiredis.ReplyError):
            if not self._relay_pinging:  # a SUBSCRIBE refused (an ACL): the connection fails
                raise redis.ResponseError(str(reply))
            self._relay_pinging = False  # the PING's, from an ACL that refuses PING: Redis answered
            return
        if not self._relay_answered:
            self._relay_answered = True
            self._recovered("relay")
        if isinstance(reply, list) and len(reply) == 3 and reply[0] == b"message":
            try:
                self._deliver(reply[1], reply[2])
            except Exception as exc:  # a message this replica cannot read: it, not the relay, is lost
                self.unreadable += 1
                if self.unreadable == 1 or self.unreadable % 1000 == 0:
                    log.warning("redis relay: %d unreadable message(s) dropped, the last on %r (%s: %s)",
                                self.unreadable, reply[1], type(exc).__name__, exc)

    def _deliver(self, channel: bytes | str, data: Any) -> None:
        name = channel.decode() if isinstance(channel, bytes) else channel
        watched = self._relays.get(name[len(self.channel("")):])
        if watched is None or not isinstance(data, bytes) or not data:
            return
        tag, body = data[:1], data[1:]
        if tag == FRAME:
            text = frame_json(body) if watched.broadcaster.wants_json else None  # raises for bad msgpack
            self.relayed += 1
            watched.frames_in += 1
            watched.broadcaster.publish(EncodedFrame(msgpack=body, json=text))
        elif tag == HELLO:
            hello = body.decode()  # read whole before it replaces the hello the viewers have
            if not isinstance(json.loads(hello), dict):
                raise ValueError("a hello that is not a JSON object")
            keep = same_layout(watched.hello, hello)
            watched.hello = hello
            watched.broadcaster.announce(hello, keep_queue=keep)
        elif tag == END:
            self._end_relay(watched.id, body.decode(errors="replace"))

    def _end_relay(self, shared_id: str, reason: str) -> None:
        """The remote stream ended: its viewers here get an ``end`` and are closed (1001)."""
        watched = self._relays.pop(shared_id, None)
        self._missing_since.pop(shared_id, None)
        if watched is None:
            return
        watched.broadcaster.announce(json.dumps({"type": "end", "stream": shared_id, "reason": reason}))
        watched.broadcaster.end(reason)
        self._resubscribe.set()

    # -- state -----------------------------------------------------------------------------------

    def _failed(self, part: str, exc: BaseException) -> None:
        if part not in self._down:
            log.warning("redis %s: %s (%s); retrying, streams of other replicas pause meanwhile",
                        part, type(exc).__name__, exc)
        self._down[part] = type(exc).__name__

    def _recovered(self, part: str) -> None:
        if self._down.pop(part, None) is not None:
            log.warning("redis %s: answering again", part)


def _entry(raw: bytes | str) -> StreamEntry | None:
    """A registry entry as written by ``RedisBus._entry_of``; None for anything else."""
    try:
        doc = json.loads(raw)
        return StreamEntry(id=str(doc["id"]), replica=str(doc["replica"]), frames=int(doc["frames"]),
                           clients=int(doc["clients"]), rate_hz=doc.get("rate_hz"), ready=bool(doc["ready"]),
                           owner=access_from(doc.get("owner")), hello=doc.get("hello"))
    except (ValueError, KeyError, TypeError):
        return None
