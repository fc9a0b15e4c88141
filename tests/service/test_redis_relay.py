"""The Redis hop's protocol edges against a throwaway ``redis-server``, some through a TCP proxy
of the test's own that can split Redis's bytes into small writes, hold them, or cut a connection
in the middle of a message: the relay (``RedisBus._relay_loop``, its own reader parsed by
hiredis) delivers a 200 KB frame read in pieces and messages dribbled a few bytes a write,
whole and once; a channel let go of delivers nothing more and one watched again delivers new
messages; a connection cut mid-message is a gap, then frames, with no task left behind; a
message it cannot read is dropped, not the relay. The publisher (``Publisher``, replies off with
a PING) keeps its replies in step when Redis answers slowly, reconnects when it answers too
slowly, and keeps each channel's order across a reconnect; a Redis whose CLIENT command is
renamed away leaves replies on. An ACL that refuses PING ends neither side's connection; one
that refuses PUBLISH fails every publisher connection at its check."""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import os
import shutil
import signal
import subprocess
import time
from collections.abc import Awaitable, Callable

import pytest
import redis
import redis.asyncio as aioredis

from service.server.broadcast import Broadcaster
from service.server.bus import redis_bus
from service.server.bus.base import Watched
from service.server.bus.codec import FRAME
from service.server.bus.publisher import Publisher
from service.server.protocol import EncodedFrame
from tests.service.serving import free_port
from tests.service.test_redis_publisher import _client, _run, _until


class _Recorder(Broadcaster):
    """A relay's broadcaster that keeps what it is given (the frames a viewer would get)."""

    def __init__(self) -> None:
        super().__init__()
        self.got: list[bytes] = []

    def publish(self, frame: EncodedFrame) -> None:  # type: ignore[override]
        self.got.append(frame.msgpack)


class _Proxy:
    """TCP from the code to Redis at ``upstream``; what Redis sends goes on in pieces of
    ``chunk`` bytes (each its own write, a loop turn apart), each held ``delay_s``; ``cut(marker)``
    closes the next connection whose bytes from Redis contain ``marker``, half-way through it."""

    def __init__(self, upstream: int) -> None:
        self.upstream = upstream
        self.chunk: int | None = None
        self.delay_s = 0.0
        self.marker: bytes | None = None
        self.cuts = 0
        self.connections = 0
        self._server: asyncio.Server | None = None
        self._tasks: set[asyncio.Task[None]] = set()
        self._writers: list[asyncio.StreamWriter] = []

    async def start(self) -> str:
        self._server = await asyncio.start_server(self._serve, "127.0.0.1", 0)
        return f"redis://127.0.0.1:{self._server.sockets[0].getsockname()[1]}"

    async def close(self) -> None:
        assert self._server is not None
        self._server.close()
        for w in self._writers:
            w.transport.abort()
        for t in list(self._tasks):
            t.cancel()
        for t in list(self._tasks):
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
        await self._server.wait_closed()

    async def _serve(self, c_reader: asyncio.StreamReader, c_writer: asyncio.StreamWriter) -> None:
        self.connections += 1
        s_reader, s_writer = await asyncio.open_connection("127.0.0.1", self.upstream)
        self._writers += [c_writer, s_writer]
        up = asyncio.create_task(self._pipe(c_reader, s_writer, shaped=False))
        down = asyncio.create_task(self._pipe(s_reader, c_writer, shaped=True))
        self._tasks |= {up, down}
        await asyncio.wait({up, down}, return_when=asyncio.FIRST_COMPLETED)
        for w in (c_writer, s_writer):
            w.transport.abort()
        for t in (up, down):
            t.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
            self._tasks.discard(t)

    async def _pipe(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, *,
                    shaped: bool) -> None:
        while data := await reader.read(1 << 16):
            if not shaped:
                writer.write(data)
                continue
            if self.marker is not None and (at := data.find(self.marker)) >= 0:
                self.marker = None
                writer.write(data[:at + len(data[at:]) // 2])  # the marked message, half of it
                await writer.drain()
                self.cuts += 1
                return  # both sides closed: Redis's connection and the code's
            step = self.chunk or len(data)
            for i in range(0, len(data), step):
                if self.delay_s:
                    await asyncio.sleep(self.delay_s)
                writer.write(data[i:i + step])
                await writer.drain()
                if self.chunk:
                    await asyncio.sleep(0.001)


def _relaying(url: str, socket_timeout: float = 2.0) -> tuple[redis_bus.RedisBus, aioredis.Redis]:
    bus = redis_bus.RedisBus(url, prefix="jt-relay:", replica="here")
    bus._client = client = _client(url, socket_timeout=socket_timeout)
    return bus, client


def _watch(bus: redis_bus.RedisBus, shared_id: str) -> tuple[Watched, _Recorder]:
    recorder = _Recorder()
    watched = Watched(id=shared_id, owner=None, hello=None, broadcaster=recorder)
    bus._relays[shared_id] = watched
    bus._resubscribe.set()
    return watched, recorder


async def _subscribed(admin: aioredis.Redis, channel: str, n: int = 1) -> None:
    deadline = asyncio.get_running_loop().time() + 30
    while int(dict(await admin.pubsub_numsub(channel))[channel.encode()]) != n:
        assert asyncio.get_running_loop().time() < deadline, f"{channel} never had {n} subscriber(s)"
        await asyncio.sleep(0.01)


async def _stop(task: asyncio.Task[None], bus: redis_bus.RedisBus, *clients: aioredis.Redis) -> None:
    task.cancel()
    with contextlib.suppress(asyncio.CancelledError):
        await task
    for c in clients:
        await c.aclose()
    bus._tickets.client.close()
    left = [t for t in asyncio.all_tasks() if t is not asyncio.current_task() and not t.done()
            and "redis" in t.get_name()]
    assert not left, f"tasks left behind: {left}"


def test_the_relay_delivers_a_large_frame_read_in_pieces_and_messages_dribbled_a_few_bytes_a_write() -> None:
    async def test(url: str, pid: int) -> None:
        proxy = _Proxy(int(url.rsplit(":", 1)[1]))
        bus, client = _relaying(await proxy.start())
        _, got = _watch(bus, "s")
        task = asyncio.create_task(bus._relay_loop(), name="redis relay (test)")
        admin = _client(url)
        await _subscribed(admin, bus.channel("s"))
        big = bytes(range(256)) * 800  # 200 KB: several reads of 64 KB, the frame whole only in the last
        await admin.publish(bus.channel("s"), FRAME + big)
        pipe = admin.pipeline(transaction=False)
        for i in range(200):  # small ones in a burst: many a read
            pipe.publish(bus.channel("s"), FRAME + b"%04d" % i)
        await pipe.execute()
        await _until(lambda: len(got.got) == 201, "the large frame and the burst relayed")
        assert got.got[0] == big and got.got[1:] == [b"%04d" % i for i in range(200)]
        proxy.chunk = 5  # a few bytes a write: every message split, headers and bodies alike
        for i in range(10):
            await admin.publish(bus.channel("s"), FRAME + b"dribbled\r\n%02d" % i)
        await _until(lambda: len(got.got) == 211, "the dribbled messages relayed", timeout=60)
        assert got.got[201:] == [b"dribbled\r\n%02d" % i for i in range(10)]
        assert bus.relayed == 211 and "relay" not in bus._down and proxy.connections == 1
        await _stop(task, bus, client, admin)
        await proxy.close()

    _run(test)


def test_a_channel_let_go_of_delivers_nothing_more_and_one_watched_again_delivers_new_messages() -> None:
    async def test(url: str, pid: int) -> None:
        bus, client = _relaying(url)
        _, got_a = _watch(bus, "a")
        b, got_b = _watch(bus, "b")
        task = asyncio.create_task(bus._relay_loop(), name="redis relay (test)")
        admin = _client(url)
        await _subscribed(admin, bus.channel("a"))
        await _subscribed(admin, bus.channel("b"))
        stop = asyncio.Event()
        sent = {"a": 0, "b": 0}

        async def flow() -> None:  # both channels, all along
            while not stop.is_set():
                for s in ("a", "b"):
                    await admin.publish(bus.channel(s), FRAME + b"%s%06d" % (s.encode(), sent[s]))
                    sent[s] += 1
                await asyncio.sleep(0.001)

        flowing = asyncio.create_task(flow())
        await _until(lambda: len(got_b.got) >= 20, "b's messages flow")
        b.viewers = 1
        bus.release(b)  # its last viewer leaves while messages flow
        before = len(got_b.got)
        await _subscribed(admin, bus.channel("b"), 0)
        await asyncio.sleep(0.2)
        assert len(got_b.got) == before, "a message of a channel let go of reached its viewer"
        assert "b" not in bus._relays
        _, got_b2 = _watch(bus, "b")  # a new viewer: a new relay, subscribed again
        await _subscribed(admin, bus.channel("b"))
        start = sent["b"]
        await _until(lambda: any(int(m[1:]) >= start for m in got_b2.got), "b's new messages relayed")
        stop.set()
        await flowing
        await _until(lambda: len(got_a.got) == sent["a"], "every message of a relayed")
        assert got_a.got == [b"a%06d" % i for i in range(sent["a"])], "a: each once, in order"
        numbers = [int(m[1:]) for m in got_b.got + got_b2.got]
        assert numbers == sorted(set(numbers)), "b: never twice, never out of order"
        assert len(got_b.got) == before
        await _stop(task, bus, client, admin)

    _run(test)


def test_a_connection_cut_mid_message_is_a_gap_then_frames_and_leaves_no_task(
        caplog: pytest.LogCaptureFixture) -> None:
    async def test(url: str, pid: int) -> None:
        proxy = _Proxy(int(url.rsplit(":", 1)[1]))
        bus, client = _relaying(await proxy.start())
        _, got = _watch(bus, "s")
        task = asyncio.create_task(bus._relay_loop(), name="redis relay (test)")
        admin = _client(url)
        await _subscribed(admin, bus.channel("s"))
        await admin.publish(bus.channel("s"), FRAME + b"before")
        await _until(lambda: got.got == [b"before"], "a frame before the cut")
        proxy.marker = b"CUT-HERE"
        await admin.publish(bus.channel("s"), FRAME + b"x" * 100_000 + b"CUT-HERE" + b"y" * 100_000)
        await _until(lambda: "relay" in bus._down, "the cut is seen")
        assert proxy.cuts == 1
        await _until(lambda: "relay" not in bus._down, "subscribed again")
        await _subscribed(admin, bus.channel("s"))
        await admin.publish(bus.channel("s"), FRAME + b"after")
        await _until(lambda: len(got.got) >= 2, "frames again")
        assert got.got == [b"before", b"after"], "the cut message is a gap, never half a frame"
        assert proxy.connections == 2
        await _stop(task, bus, client, admin)
        await proxy.close()

    _run(test)
    unhandled = [r for r in caplog.records if r.name == "asyncio" and r.levelname == "ERROR"]
    assert not unhandled, [r.getMessage() for r in unhandled]


def test_the_publisher_keeps_its_replies_in_step_with_a_slow_redis_and_reconnects_when_too_slow() -> None:
    async def test(url: str, pid: int) -> None:
        proxy = _Proxy(int(url.rsplit(":", 1)[1]))
        client = _client(await proxy.start(), socket_timeout=1.0)
        failed: list[BaseException] = []
        pub = Publisher(on_failed=failed.append, on_recovered=lambda: None, ping_s=0.05, retry_s=0.05)
        task = asyncio.create_task(pub.run(client))
        admin = _client(url)
        sub = admin.pubsub(ignore_subscribe_messages=True)
        await sub.subscribe("jt-test:slow")
        got: list[bytes] = []

        async def receive() -> None:
            while True:
                message = await sub.get_message(ignore_subscribe_messages=True, timeout=0.1)
                if message is not None:
                    got.append(message["data"])

        receiving = asyncio.create_task(receive())
        await _until(lambda: pub.quiet and pub.pings >= 1, "connected, replies off, pinging")
        proxy.delay_s = 0.3  # each answer late, but within the socket timeout
        pings = pub.pings
        sent = 0
        deadline = asyncio.get_running_loop().time() + 3
        while asyncio.get_running_loop().time() < deadline:
            pub.send("jt-test:slow", b"%06d" % sent)
            sent += 1
            await asyncio.sleep(0.005)
        assert not failed, failed
        assert pub.pings >= pings + 3, "slow pings answered, each read as its own"
        await _until(lambda: len(got) == sent, "every message received")
        assert got == [b"%06d" % i for i in range(sent)]
        proxy.delay_s = 1.5  # later than the socket timeout: the connection ends, the next one too
        await _until(lambda: bool(failed), "a PING answered too late ends the connection")
        assert isinstance(failed[0], (redis.TimeoutError, TimeoutError)), failed
        proxy.delay_s = 0.0
        connections = proxy.connections
        await _until(lambda: proxy.connections > connections and pub.quiet and pub._writer is not None,
                     "connected again")
        pings = pub.pings
        await _until(lambda: pub.pings >= pings + 5, "pings answered on the new connection")
        failures = len(failed)
        pub.send("jt-test:slow", b"after")
        await _until(lambda: b"after" in got, "a message after the reconnect")
        await asyncio.sleep(0.3)
        assert len(failed) == failures, failed[failures:]
        receiving.cancel()
        task.cancel()
        for t in (receiving, task):
            with contextlib.suppress(asyncio.CancelledError):
                await t
        left = [t for t in asyncio.all_tasks() if "liveness" in t.get_name() and not t.done()]
        assert not left, f"the publisher left its liveness task behind: {left}"
        await sub.aclose()
        for c in (client, admin):
            await c.aclose()
        await proxy.close()

    _run(test)


def test_the_publisher_keeps_each_channels_order_across_a_reconnect() -> None:
    async def test(url: str, pid: int) -> None:
        client = _client(url, socket_timeout=1.0)
        failed: list[BaseException] = []
        pub = Publisher(on_failed=failed.append, on_recovered=lambda: None, ping_s=0.05, retry_s=0.05)
        task = asyncio.create_task(pub.run(client))
        admin = _client(url)
        sub = admin.pubsub(ignore_subscribe_messages=True)
        channels = ("jt-test:c1", "jt-test:c2")
        await sub.subscribe(*channels)
        got: dict[str, list[int]] = {c: [] for c in channels}

        async def receive() -> None:
            while True:
                message = await sub.get_message(ignore_subscribe_messages=True, timeout=0.1)
                if message is not None:
                    got[message["channel"].decode()].append(int(message["data"]))

        receiving = asyncio.create_task(receive())
        await _until(lambda: pub.quiet and pub._writer is not None, "connected, replies off")
        sent = 0
        kills = 0
        deadline = asyncio.get_running_loop().time() + 20
        while kills < 3 or len(failed) < 3:
            assert asyncio.get_running_loop().time() < deadline, (kills, failed)
            for c in channels:
                pub.send(c, b"%d" % sent)
            sent += 1
            if sent % 200 == 100 and kills == len(failed):  # Redis drops the publisher mid-flow
                kills += await admin.client_kill_filter(_type="normal", skipme=True) and 1
            await asyncio.sleep(0.001)
        await _until(lambda: pub._writer is not None and not pub.outbox, "connected again")
        for c in channels:
            pub.send(c, b"%d" % sent)
        await _until(lambda: all(sent in got[c] for c in channels), "the last messages received")
        for c in channels:
            assert got[c] == sorted(set(got[c])), f"{c}: out of order or twice across a reconnect"
            assert len(got[c]) > sent // 2, f"{c}: most messages received ({len(got[c])} of {sent})"
        receiving.cancel()
        task.cancel()
        for t in (receiving, task):
            with contextlib.suppress(asyncio.CancelledError):
                await t
        for c in (client, admin):
            await c.aclose()

    _run(test)


def _run_renamed(test: Callable[[str], Awaitable[None]]) -> None:
    """``test(url)`` on a ``redis-server`` of its own whose CLIENT command is renamed away."""
    binary = shutil.which("redis-server")
    if binary is None:
        pytest.skip("no redis-server on PATH")
    port = free_port()
    proc = subprocess.Popen([binary, "--port", str(port), "--bind", "127.0.0.1", "--save", "", "--appendonly",
                             "no", "--rename-command", "CLIENT", ""],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 20
        while True:
            with contextlib.suppress(redis.RedisError, OSError):
                if redis.Redis(port=port, socket_timeout=2).ping():
                    break
            assert proc.poll() is None and time.monotonic() < deadline, "redis-server did not start"
            time.sleep(0.05)
        with concurrent.futures.ThreadPoolExecutor(max_workers=1) as pool:
            pool.submit(asyncio.run, test(f"redis://127.0.0.1:{port}")).result()
    finally:
        proc.kill()
        proc.wait(10)


def test_a_redis_without_the_client_command_leaves_replies_on_and_each_is_read() -> None:
    async def test(url: str) -> None:
        client = _client(url)
        failed: list[BaseException] = []
        pub = Publisher(on_failed=failed.append, on_recovered=lambda: None, check_channel="jt-test:check")
        task = asyncio.create_task(pub.run(client))
        await _until(lambda: pub._writer is not None, "connected")
        assert not pub.quiet and not failed
        for i in range(50):
            pub.send("jt-test:loud", b"%d" % i)
        await _until(lambda: pub.unanswered == 0, "every reply read")
        assert pub.published >= 50 and not failed
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        await client.aclose()

    _run_renamed(test)


def test_a_message_that_cannot_be_read_is_dropped_and_the_relay_goes_on() -> None:
    async def test(url: str, pid: int) -> None:
        bus, client = _relaying(url)
        watched, got = _watch(bus, "s")
        watched.hello = '{"type": "hello", "stream": "s"}'
        task = asyncio.create_task(bus._relay_loop(), name="redis relay (test)")
        admin = _client(url)
        await _subscribed(admin, bus.channel("s"))
        await admin.publish(bus.channel("s"), b"h{not json")  # a hello the relay cannot read
        await admin.publish(bus.channel("s"), b"h\xff\xfe")  # nor UTF-8
        await admin.publish(bus.channel("s"), FRAME + b"after")
        await _until(lambda: got.got == [b"after"], "the frame after the unreadable hellos relayed")
        assert bus.unreadable == 2 and not task.done()
        assert watched.hello == '{"type": "hello", "stream": "s"}', "an unreadable hello replaces nothing"
        await _stop(task, bus, client, admin)

    _run(test)


def test_a_publisher_whose_ping_an_acl_refuses_stays_up_and_one_whose_publish_it_refuses_fails() -> None:
    async def test(url: str, pid: int) -> None:
        admin = _client(url)
        await admin.execute_command("ACL", "SETUSER", "noping", "on", ">pw", "~*", "allchannels", "+@all",
                                    "-ping")
        client = _client(url.replace("redis://", "redis://noping:pw@"), socket_timeout=1.0)
        failed: list[BaseException] = []
        pub = Publisher(on_failed=failed.append, on_recovered=lambda: None, ping_s=0.05, retry_s=0.05,
                        check_channel="jt-test:check")
        task = asyncio.create_task(pub.run(client))
        await _until(lambda: pub.pings >= 10, "pings answered (by an error: Redis answered)")
        assert pub.quiet and not failed, failed  # one connection all along, replies off
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        # an ACL that refuses PUBLISH itself: every connection fails at its check, nothing is written
        await admin.execute_command("ACL", "SETUSER", "nopublish", "on", ">pw", "~*", "allchannels", "+@all",
                                    "-publish")
        refused_client = _client(url.replace("redis://", "redis://nopublish:pw@"), socket_timeout=1.0)
        refused = Publisher(on_failed=failed.append, on_recovered=lambda: None, retry_s=0.05,
                            check_channel="jt-test:check")
        task = asyncio.create_task(refused.run(refused_client))
        await _until(lambda: len(failed) >= 3, "the refused check ends each connection")
        assert all(isinstance(exc, redis.ResponseError) for exc in failed), failed
        refused.send("jt-test:check", b"never")
        assert refused.direct == 0
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        for c in (client, admin, refused_client):
            await c.aclose()

    _run(test)


def test_a_relay_whose_ping_an_acl_refuses_stays_up(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(redis_bus, "_HEALTH_S", 0.1)  # a PING after 0.1 s of silence, not 5 s
    monkeypatch.setattr(redis_bus, "_WATCH_S", 0.02)

    async def test(url: str, pid: int) -> None:
        admin = _client(url)
        await admin.execute_command("ACL", "SETUSER", "noping", "on", ">pw", "~*", "allchannels", "+@all",
                                    "-ping")
        bus, client = _relaying(url.replace("redis://", "redis://noping:pw@"))
        failed: list[BaseException] = []
        bus._failed = lambda part, exc: failed.append(exc)  # type: ignore[method-assign]
        _, got = _watch(bus, "s")
        task = asyncio.create_task(bus._relay_loop(), name="redis relay (test)")
        await _subscribed(admin, bus.channel("s"))
        await asyncio.sleep(1.0)  # silent: a PING every 0.1 s or so, each refused
        assert not failed, failed
        await admin.publish(bus.channel("s"), FRAME + b"after")
        await _until(lambda: got.got == [b"after"], "frames on the same connection")
        await _stop(task, bus, client, admin)

    _run(test)


def test_a_publisher_on_a_client_without_a_socket_timeout_still_notices_a_silent_redis() -> None:
    async def test(url: str, pid: int) -> None:
        client = aioredis.Redis.from_url(url, socket_timeout=None)
        failed: list[BaseException] = []
        pub = Publisher(on_failed=failed.append, on_recovered=lambda: None, ping_s=0.05)
        task = asyncio.create_task(pub.run(client))
        await _until(lambda: pub.pings >= 1, "pinging")
        os.kill(pid, signal.SIGSTOP)  # answers nothing: only a timeout ends the wait for the PONG
        try:
            await _until(lambda: bool(failed), "a silent Redis noticed", timeout=10)
        finally:
            os.kill(pid, signal.SIGCONT)
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        await client.aclose()

    _run(test)
