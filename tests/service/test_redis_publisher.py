"""``Publisher`` (service/server/bus/publisher.py) against a throwaway ``redis-server``: a message
sent while the connection is up is written by ``send`` itself (no task, no loop turn), the
messages queued while Redis reads nothing are written after the direct ones, in order, and a
Redis that stops answering ends the connection: what was queued is a gap, then frames again.
The publisher runs with replies off (a PING for liveness, a refused PUBLISH seen at connect); the
relay (``RedisBus._relay_loop``) reads its subscription itself, notices a silent Redis by a PING
and closes its connection when nothing is wanted."""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import os
import signal
import socket
from collections.abc import Awaitable, Callable

import pytest
import redis.asyncio as aioredis
from redis.asyncio.retry import Retry
from redis.backoff import NoBackoff

from service.server.broadcast import Broadcaster
from service.server.bus import redis_bus
from service.server.bus.base import Watched
from service.server.bus.codec import FRAME
from service.server.bus.publisher import Publisher
from tests.redis_fixtures import throwaway_redis
from tests.service.serving import free_port

CHANNEL = "jt-test:publisher"


def _client(url: str, socket_timeout: float = 10.0) -> aioredis.Redis:
    return aioredis.Redis.from_url(url, socket_timeout=socket_timeout, socket_connect_timeout=10.0,
                                   retry=Retry(NoBackoff(), 0))


async def _until(check: Callable[[], bool], what: str, timeout: float = 30.0) -> None:
    deadline = asyncio.get_running_loop().time() + timeout
    while not check():
        if asyncio.get_running_loop().time() > deadline:
            raise AssertionError(f"not within {timeout} s: {what}")
        await asyncio.sleep(0.01)


def _connected(pub: Publisher) -> Callable[[], bool]:
    """True once the publisher is connected and writes directly (its outbox is empty)."""
    def check() -> bool:
        before = pub.direct
        pub.send(CHANNEL, b"probe")
        return pub.direct > before
    return check


async def _received(url: str, ready: asyncio.Event, out: list[bytes], stop: asyncio.Event) -> None:
    sub = _client(url).pubsub(ignore_subscribe_messages=True)
    await sub.subscribe(CHANNEL)
    ready.set()
    try:
        while not stop.is_set():
            message = await sub.get_message(ignore_subscribe_messages=True, timeout=0.1)
            if message is not None and message["type"] == "message":
                out.append(message["data"])
    finally:
        await sub.aclose()


def _run(test: Callable[[str, int], Awaitable[None]]) -> None:
    """``test(url, pid)`` on a throwaway ``redis-server`` of its own (``pid``: to stop it)."""
    port = free_port()
    with throwaway_redis(port) as server:
        try:
            # asyncio.run on a thread of its own: an earlier test (a browser driver) may have left
            # an event loop running on the main thread, where asyncio.run refuses (seen in CI)
            with concurrent.futures.ThreadPoolExecutor(max_workers=1) as pool:
                pool.submit(asyncio.run, test(f"redis://127.0.0.1:{port}", server.pid)).result()
        finally:
            os.kill(server.pid, signal.SIGCONT)  # never leave it stopped for the kill


def test_a_message_is_written_by_send_and_a_backlog_keeps_the_order() -> None:
    async def test(url: str, pid: int) -> None:
        client = _client(url)
        pub = Publisher(on_failed=lambda exc: None, on_recovered=lambda: None, write_buffer_max=16 * 1024)
        task = asyncio.create_task(pub.run(client))
        ready, stop, got = asyncio.Event(), asyncio.Event(), []
        reader = asyncio.create_task(_received(url, ready, got, stop))
        await ready.wait()
        await _until(_connected(pub), "the publisher writes directly")
        published = pub.published
        for i in range(10):  # no await between: written without the loop turning
            pub.send(CHANNEL, b"m%06d" % i)
        assert pub.published == published + 10 and not pub.outbox
        assert pub._writer is not None  # a small send buffer (no autotuning to MBs): the backlog comes soon
        pub._writer.get_extra_info("socket").setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 64 * 1024)
        os.kill(pid, signal.SIGSTOP)  # Redis reads nothing: the socket's buffers fill, then the outbox
        sent = 10
        payload = b"x" * 1000
        while not pub.outbox and sent < 6000:
            pub.send(CHANNEL, b"m%06d" % sent + payload)
            sent += 1
            if sent % 100 == 0:
                await asyncio.sleep(0)
        assert pub.outbox, f"{sent} messages of 1 kB all written while Redis was stopped"
        queued = len(pub.outbox)
        for _ in range(20):
            pub.send(CHANNEL, b"m%06d" % sent)
            sent += 1
        assert len(pub.outbox) == queued + 20  # behind the queue, not written past it
        os.kill(pid, signal.SIGCONT)
        direct = pub.direct
        for _ in range(20_000):  # one a loop turn while the backlog drains: never written past it
            pub.send(CHANNEL, b"m%06d" % sent)
            sent += 1
            await asyncio.sleep(0)
            if not pub.outbox and pub.direct > direct + 10:
                break
        assert not pub.outbox and pub.direct > direct + 10, "direct again once the backlog is written"
        await _until(lambda: len([m for m in got if m.startswith(b"m")]) >= sent, "every message received")
        numbers = [int(m[1:7]) for m in got if m.startswith(b"m")]
        assert numbers == list(range(sent)), "each once, in order"
        assert pub.dropped == 0
        stop.set()
        await reader
        task.cancel()
        await client.aclose()

    _run(test)


def test_a_redis_that_stops_answering_is_a_gap_then_messages_again() -> None:
    async def test(url: str, pid: int) -> None:
        client = _client(url, socket_timeout=0.5)
        failed: list[BaseException] = []
        pub = Publisher(on_failed=failed.append, on_recovered=lambda: None, retry_s=0.1)
        task = asyncio.create_task(pub.run(client))
        ready, stop, got = asyncio.Event(), asyncio.Event(), []
        reader = asyncio.create_task(_received(url, ready, got, stop))
        await ready.wait()
        await _until(_connected(pub), "the publisher writes directly")
        os.kill(pid, signal.SIGSTOP)  # answers nothing for longer than the socket timeout
        pub.send(CHANNEL, b"before")
        await _until(lambda: bool(failed), "the unanswered message ends the connection")
        failures = len(failed)
        for _ in range(5):
            pub.send(CHANNEL, b"lost")  # queued while there is no connection
        assert len(pub.outbox) == 5
        await _until(lambda: len(failed) > failures, "the next connection fails too")
        assert not pub.outbox and pub.dropped >= 5  # dropped: a gap, not a backlog
        os.kill(pid, signal.SIGCONT)
        await _until(_connected(pub), "connected again, writing directly", timeout=60)
        pub.send(CHANNEL, b"after")
        await _until(lambda: b"after" in got, "a message after the outage arrives")
        assert b"lost" not in got
        stop.set()
        await reader
        task.cancel()
        await client.aclose()

    _run(test)


def test_replies_are_off_with_a_ping_for_liveness_and_a_refused_publish_is_seen() -> None:
    async def test(url: str, pid: int) -> None:
        admin = _client(url)
        await admin.execute_command("ACL", "SETUSER", "nopub", "on", ">pw", "~*", "resetchannels", "&other:*",
                                    "+@all")
        await admin.execute_command("ACL", "SETUSER", "noclient", "on", ">pw", "~*", "allchannels", "+@all",
                                    "-client")
        host = url.removeprefix("redis://")
        ready, stop, got = asyncio.Event(), asyncio.Event(), []
        reader = asyncio.create_task(_received(url, ready, got, stop))
        await ready.wait()
        # replies off: no reply per message, a PING every ping_s answered
        client = _client(url)
        pub = Publisher(on_failed=lambda exc: None, on_recovered=lambda: None, ping_s=0.05,
                        check_channel=CHANNEL)
        task = asyncio.create_task(pub.run(client))
        await _until(_connected(pub), "the publisher writes directly")
        assert pub.quiet
        for i in range(100):
            pub.send(CHANNEL, b"q%03d" % i)
        assert pub.unanswered == 0
        pings = pub.pings
        await _until(lambda: pub.pings >= pings + 3, "pings answered")
        await _until(lambda: len([m for m in got if m.startswith(b"q")]) == 100, "every message received")
        assert [m for m in got if m.startswith(b"q")] == [b"q%03d" % i for i in range(100)]
        assert b"" in got  # the connection's check: an empty message on check_channel
        task.cancel()
        # an ACL that refuses the channel: the check fails every connection, nothing is written directly
        failed: list[BaseException] = []
        refused_client = _client(f"redis://nopub:pw@{host}")
        refused = Publisher(on_failed=failed.append, on_recovered=lambda: None, retry_s=0.05,
                            check_channel=CHANNEL)
        task = asyncio.create_task(refused.run(refused_client))
        await _until(lambda: len(failed) >= 2, "the refused check ends each connection")
        assert all("permission" in str(exc).lower() or "NOPERM" in str(exc) for exc in failed), failed
        refused.send(CHANNEL, b"never")
        assert refused.direct == 0
        task.cancel()
        # an ACL that refuses CLIENT: replies stay on and are read
        loud_client = _client(f"redis://noclient:pw@{host}")
        loud = Publisher(on_failed=lambda exc: None, on_recovered=lambda: None, check_channel=CHANNEL)
        task = asyncio.create_task(loud.run(loud_client))
        await _until(_connected(loud), "the publisher writes directly, replies on")
        assert not loud.quiet
        for i in range(20):
            loud.send(CHANNEL, b"l%03d" % i)
        await _until(lambda: loud.unanswered == 0, "every reply read")
        await _until(lambda: len([m for m in got if m.startswith(b"l")]) == 20, "every message received")
        assert b"never" not in got
        task.cancel()
        stop.set()
        await reader
        for c in (admin, client, refused_client, loud_client):
            await c.aclose()

    _run(test)


def test_the_relay_reads_its_subscription_pings_a_silent_redis_and_lets_go_when_unwanted(
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(redis_bus, "_HEALTH_S", 0.2)  # a PING after 0.2 s of silence, not 5 s
    monkeypatch.setattr(redis_bus, "_WATCH_S", 0.05)

    async def test(url: str, pid: int) -> None:
        bus = redis_bus.RedisBus(url, prefix="jt-relay:", replica="here")
        bus._client = client = _client(url, socket_timeout=0.5)
        watched = Watched(id="s", owner=None, hello=None, broadcaster=Broadcaster())
        bus._relays = {"s": watched}
        task = asyncio.create_task(bus._relay_loop())
        admin = _client(url)

        async def subscribers() -> int:
            return int(dict(await admin.pubsub_numsub(bus.channel("s")))[bus.channel("s").encode()])

        deadline = asyncio.get_running_loop().time() + 30
        while await subscribers() < 1:
            assert asyncio.get_running_loop().time() < deadline, "the relay never subscribed"
            await asyncio.sleep(0.01)
        for i in range(300):  # many at once: several messages a read
            await admin.publish(bus.channel("s"), FRAME + b"%04d" % i)
        await admin.publish(bus.channel("other"), FRAME + b"not relayed")
        await _until(lambda: watched.frames_in == 300, "every frame relayed")
        assert bus.relayed == 300 and "relay" not in bus._down
        os.kill(pid, signal.SIGSTOP)  # silent: only the PING can tell
        await _until(lambda: "relay" in bus._down, "a PING unanswered ends the connection", timeout=10)
        os.kill(pid, signal.SIGCONT)
        await _until(lambda: "relay" not in bus._down, "subscribed again", timeout=30)
        while await subscribers() < 1:
            await asyncio.sleep(0.01)
        await admin.publish(bus.channel("s"), FRAME + b"after")
        await _until(lambda: watched.frames_in == 301, "frames again")
        bus._relays.clear()  # nothing wanted: the subscriber connection closes
        bus._resubscribe.set()
        deadline = asyncio.get_running_loop().time() + 30
        while await subscribers() > 0:
            assert asyncio.get_running_loop().time() < deadline, "still subscribed with nothing wanted"
            await asyncio.sleep(0.01)
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        for c in (client, admin):
            await c.aclose()
        bus._tickets.client.close()

    _run(test)


def test_a_frame_is_written_as_pack_command_would_write_it() -> None:
    conn = _client("redis://127.0.0.1:1").connection_pool.make_connection()
    pub = Publisher(on_failed=lambda exc: None, on_recovered=lambda: None)
    for channel, message in (("jt:frames:live-r1", b"f" + bytes(range(256))), ("jt:frames:ü-2", b""),
                             ("jt:frames:live-r1", b"h{}\r\n")):
        written = b"".join(pub._packed(channel, message))  # what send and the backlog's batches write
        assert written == b"".join(conn.pack_command("PUBLISH", channel, message))


def test_the_core_is_offered_once_after_each_loop_turn_that_wrote(monkeypatch: pytest.MonkeyPatch) -> None:
    """``yield_core``: one ``os.sched_yield`` at the start of the turn after a turn's direct writes,
    never within the turn (the writes of one turn all go before it), none after a turn without."""
    calls: list[int] = []  # pub.direct at each yield

    async def test(url: str, pid: int) -> None:
        client = _client(url)
        pubs = {on: Publisher(on_failed=lambda exc: None, on_recovered=lambda: None, yield_core=on)
                for on in (True, False)}
        monkeypatch.setattr(os, "sched_yield", lambda: calls.append(pubs[True].direct))
        tasks = [asyncio.create_task(pub.run(client)) for pub in pubs.values()]
        for pub in pubs.values():
            await _until(_connected(pub), "the publisher writes directly")
        await asyncio.sleep(0)
        await asyncio.sleep(0)
        pub, off = pubs[True], pubs[False]
        assert off.yields == 0 and pub.yields == len(calls) >= 1
        for turn in range(3):
            before = len(calls)
            for i in range(10):  # one turn: no await between
                pub.send(CHANNEL, b"t%d-%d" % (turn, i))
                off.send(CHANNEL, b"o%d-%d" % (turn, i))
            assert len(calls) == before, "not within the turn that writes"
            await asyncio.sleep(0)
            assert calls[before:] == [pub.direct], "once, after all ten writes of the turn"
            await asyncio.sleep(0)  # a turn without writes
            assert len(calls) == before + 1
        assert off.yields == 0 and pub.yields == len(calls)
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        await client.aclose()

    _run(test)
