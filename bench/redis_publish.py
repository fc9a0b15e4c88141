"""CPU per frame of a replica's side of the Redis hop: the publisher against the loop it replaced.

    .venv/bin/python bench/redis_publish.py [--frames 30000] [--burst 50] [--repeat 2] [--relay]

A throwaway ``redis-server`` (no persistence, nobody subscribed) and, in this process, for each
variant in turn, ``--frames`` frames of 300 bytes offered ``--burst`` at a time (the frames of a
batch of ingest streams), one event-loop turn between bursts, until Redis has answered them all:

- ``pipeline``: the loop ``RedisBus`` had before ``service/server/bus/publisher.py`` (each batch
  one ``pipeline(transaction=False)`` of ``PUBLISH``, the next batch only after its replies);
- ``replies``: ``Publisher(replies_off=False)`` (written as they come, the replies read by a task
  of their own: the publisher before ``CLIENT REPLY OFF``);
- ``publisher``: ``Publisher`` as ``RedisBus`` runs it (``CLIENT REPLY OFF``, a ``PING`` every
  ``ping_s``, here 0.05 s so that the run sees some; the run ends once a ``PING`` written after
  the last frame is answered).

Reported: CPU (``time.process_time``, this process) per frame and the wall time of the run.

``--relay``: instead, the other end of the hop: CPU (``time.thread_time`` of the event loop's
thread) per message of a subscriber on 50 channels while a thread publishes ``--frames`` messages
of 300 bytes in pipelines of 500, alternately ``--repeat`` times: ``get_message`` (redis-py's
``PubSub.get_message``, one call a message, the relay before; hiredis parser) and ``bus`` (the
read loop of ``RedisBus._relay``: the socket read as it comes and parsed by hiredis, each frame
delivered to a ``Broadcaster`` without viewers).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import os
import shutil
import socket
import subprocess
import sys
import time
from collections import deque
from functools import partial
from pathlib import Path
from typing import Any

import redis
import redis.asyncio as aioredis
from redis._parsers import _AsyncHiredisParser
from redis.asyncio.retry import Retry
from redis.backoff import NoBackoff

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from service.server.bus.publisher import Publisher

MESSAGE = b"f" + os.urandom(299)
CHANNEL = "bench:publish"


def client(url: str) -> aioredis.Redis:
    return aioredis.Redis.from_url(url, socket_timeout=2.0, socket_connect_timeout=2.0,
                                   retry=Retry(NoBackoff(), 0))


async def pipeline(url: str, frames: int, burst: int) -> tuple[float, float]:
    """The replaced loop: one pipeline per batch, the next after its replies."""
    c = client(url)
    outbox: deque[tuple[str, bytes]] = deque()
    wake, done = asyncio.Event(), asyncio.Event()
    sent = 0

    async def run() -> None:
        nonlocal sent
        while True:
            await wake.wait()
            wake.clear()
            while outbox:
                batch = [outbox.popleft() for _ in range(min(len(outbox), 500))]
                pipe = c.pipeline(transaction=False)
                for channel, message in batch:
                    pipe.publish(channel, message)
                await pipe.execute()
                sent += len(batch)
                if sent >= frames:
                    done.set()

    task = asyncio.create_task(run())
    await c.ping()
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(0, frames, burst):
        outbox.extend([(CHANNEL, MESSAGE)] * burst)
        wake.set()
        await asyncio.sleep(0)
    await done.wait()
    result = (time.process_time() - c0) / frames, time.perf_counter() - t0
    task.cancel()
    await c.aclose()
    return result


async def publisher(url: str, frames: int, burst: int, *, replies_off: bool = True) -> tuple[float, float]:
    c = client(url)
    pub = Publisher(on_failed=lambda exc: print(f"publisher: {exc}", file=sys.stderr),
                    on_recovered=lambda: None, replies_off=replies_off, ping_s=0.05)
    task = asyncio.create_task(pub.run(c))
    await c.ping()
    while pub._writer is None:  # connected, replies switched off
        await asyncio.sleep(0.01)
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(0, frames, burst):
        for _ in range(burst):
            pub.send(CHANNEL, MESSAGE)
        await asyncio.sleep(0)
    pings = pub.pings
    while pub.published < frames or pub.unanswered or (pub.quiet and pub.pings < pings + 2):
        await asyncio.sleep(0.001)
    result = (time.process_time() - c0) / frames, time.perf_counter() - t0
    task.cancel()
    await c.aclose()
    return result


def publish_all(sync: redis.Redis, channels: list[str], frames: int) -> None:
    """``frames`` messages round the ``channels``, pipelined 500 at a time (the relays' load)."""
    for start in range(0, frames, 500):
        pipe = sync.pipeline(transaction=False)
        for j in range(start, min(start + 500, frames)):
            pipe.publish(channels[j % len(channels)], MESSAGE)
        pipe.execute()


async def relay(url: str, frames: int, parser: type[Any]) -> tuple[float, float]:
    """CPU per message of the relay's read loop before (``get_message``) with reply parser ``parser``."""
    c = aioredis.Redis.from_url(url, socket_timeout=2.0, socket_connect_timeout=2.0, health_check_interval=5,
                                parser_class=parser)
    sub = c.pubsub(ignore_subscribe_messages=True)
    channels = [f"{CHANNEL}:frames:{i}" for i in range(50)]
    await sub.subscribe(*channels)
    sync = redis.Redis.from_url(url, socket_timeout=10.0)

    t0, c0 = time.perf_counter(), time.thread_time()
    publisher_done = asyncio.get_running_loop().run_in_executor(None, publish_all, sync, channels, frames)
    got = 0
    while got < frames:
        message = await sub.get_message(ignore_subscribe_messages=True, timeout=0.05)
        if message is not None and message["type"] == "message":
            got += 1
    result = (time.thread_time() - c0) / frames, time.perf_counter() - t0
    await publisher_done
    sync.close()
    await sub.aclose()
    await c.aclose()
    return result


async def bus_relay(url: str, frames: int) -> tuple[float, float]:
    """CPU per message of ``RedisBus._relay``'s read loop (the relay now)."""
    from service.server.broadcast import Broadcaster
    from service.server.bus.base import Watched
    from service.server.bus.redis_bus import RedisBus

    bus = RedisBus(url, prefix=f"{CHANNEL}:", replica="bench")
    bus._client = c = client(url)
    bus._relays = {str(i): Watched(id=str(i), owner=None, hello=None, broadcaster=Broadcaster())
                   for i in range(50)}
    channels = [bus.channel(str(i)) for i in range(50)]
    conn = c.connection_pool.make_connection()
    await conn.connect()
    task = asyncio.create_task(bus._relay(conn))
    sync = redis.Redis.from_url(url, socket_timeout=10.0)
    while sum(n for _, n in sync.pubsub_numsub(*channels)) < 50:
        await asyncio.sleep(0.01)

    t0, c0 = time.perf_counter(), time.thread_time()
    publisher_done = asyncio.get_running_loop().run_in_executor(None, publish_all, sync, channels, frames)
    while bus.relayed < frames:
        await asyncio.sleep(0.001)
    result = (time.thread_time() - c0) / frames, time.perf_counter() - t0
    await publisher_done
    task.cancel()
    with contextlib.suppress(asyncio.CancelledError):
        await task
    await conn.disconnect(nowait=True)
    sync.close()
    await c.aclose()
    await bus.close()
    return result


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=30_000)
    p.add_argument("--burst", type=int, default=50, help="frames offered per event-loop turn")
    p.add_argument("--repeat", type=int, default=2)
    p.add_argument("--relay", action="store_true", help="the subscribing side's parsers instead (module doc)")
    args = p.parse_args()
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = subprocess.Popen([shutil.which("redis-server") or "redis-server", "--port", str(port), "--bind",
                               "127.0.0.1", "--save", "", "--appendonly", "no"], stdout=subprocess.DEVNULL)
    url = f"redis://127.0.0.1:{port}"
    try:
        import uvloop

        for _ in range(50):  # until it listens
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.1)
        if args.relay:
            for _ in range(args.repeat):
                for name, run in (("get_message", lambda: relay(url, args.frames, _AsyncHiredisParser)),
                                  ("bus", lambda: bus_relay(url, args.frames))):
                    cpu, wall = uvloop.run(run())
                    print(f"relay, {name:11s}: {cpu * 1e6:5.1f} us CPU per message, {wall:.2f} s for "
                          f"{args.frames} messages; load average {os.getloadavg()[0]:.1f}", flush=True)
            return
        variants = (("pipeline", pipeline), ("replies", partial(publisher, replies_off=False)),
                    ("publisher", publisher))
        for _ in range(args.repeat):
            for name, variant in variants:
                cpu, wall = uvloop.run(variant(url, args.frames, args.burst))
                print(f"{name:9s}: {cpu * 1e6:5.1f} us CPU per frame, bursts of {args.burst}, "
                      f"{wall:.2f} s for {args.frames} frames; load average {os.getloadavg()[0]:.1f}",
                      flush=True)
    finally:
        server.terminate()
        server.wait(10)


if __name__ == "__main__":
    main()
