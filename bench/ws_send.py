"""Thread CPU of one binary WebSocket message sent by the server, ASGI path against direct write.

    .venv/bin/python bench/ws_send.py [--sockets 100] [--rounds 150] [--repeat 3] [--size 200]

A real uvicorn (uvloop, websockets-sansio, deflate off) on one core, a load process with
``--sockets`` websockets clients on the other (both pinned: core 0 and 1). Once all are
connected the server sends, ``--rounds`` times every 30 ms, one ``--size``-byte message to each
socket in turn, as the ingest pump publishes a round, alternately through Starlette's
``WebSocket.send_bytes`` and through ``service.server.broadcast.websocket_send`` (its direct write,
``service.server.wire``), and prints each way's thread CPU per message (kernel time of the write
included). Every send must complete without suspending (a writable socket's does).
"""

from __future__ import annotations

import argparse
import asyncio
import os
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def serve(args: argparse.Namespace, sock: socket.socket) -> None:
    import uvicorn
    from starlette.applications import Starlette
    from starlette.routing import WebSocketRoute
    from starlette.websockets import WebSocket

    from service.server.broadcast import websocket_send

    os.sched_setaffinity(0, {0})
    payload = os.urandom(args.size)
    pairs: list[tuple[Any, Any]] = []

    async def drive() -> None:
        await asyncio.sleep(0.5)
        for _ in range(args.repeat):
            for way in (1, 0):
                cpu = 0.0
                for _ in range(args.rounds):
                    t0 = time.thread_time()
                    for pair in pairs:
                        coro = pair[way](payload)
                        try:
                            coro.send(None)
                        except StopIteration:
                            continue
                        raise SystemExit("a send suspended: the sockets are not writable")
                    cpu += time.thread_time() - t0
                    await asyncio.sleep(0.03)
                name = "starlette send_bytes" if way else "websocket_send (direct)"
                print(f"{name:24s} {cpu / (args.rounds * len(pairs)) * 1e6:6.2f} us a message", flush=True)
        os._exit(0)

    async def endpoint(ws: WebSocket) -> None:
        await ws.accept()
        pairs.append((websocket_send(ws), ws.send_bytes))
        if len(pairs) == args.sockets:
            asyncio.get_running_loop().create_task(drive())
        while (await ws.receive())["type"] != "websocket.disconnect":
            pass

    app = Starlette(routes=[WebSocketRoute("/ws", endpoint)])
    uvicorn.Server(uvicorn.Config(app, loop="uvloop", ws="websockets-sansio", ws_per_message_deflate=False,
                                  log_level="warning")).run(sockets=[sock])


async def load(port: int, sockets: int) -> None:
    import websockets

    async def one() -> None:
        for _ in range(100):  # until the server listens
            try:
                c = await websockets.connect(f"ws://127.0.0.1:{port}/ws", compression=None)
            except OSError:
                await asyncio.sleep(0.1)
                continue
            async for _ in c:
                pass
            return

    await asyncio.gather(*(one() for _ in range(sockets)), return_exceptions=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sockets", type=int, default=100)
    ap.add_argument("--rounds", type=int, default=150)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--size", type=int, default=200)
    ap.add_argument("--load", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.load:
        import uvloop

        os.sched_setaffinity(0, {1})
        uvloop.run(load(args.load, args.sockets))
        return
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    client = subprocess.Popen([sys.executable, __file__, "--load", str(port), "--sockets", str(args.sockets)],
                              stderr=subprocess.DEVNULL)
    try:
        serve(args, sock)
    finally:
        client.kill()
        client.wait()


if __name__ == "__main__":
    main()
