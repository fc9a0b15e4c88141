"""Binary messages written straight to uvicorn's transport (``service.server.wire``), over a real
uvicorn on loopback: the same bytes as the ordinary send, and the ordinary send wherever it
would not write at once."""

from __future__ import annotations

import asyncio
import os
import socket
import threading
import time

import pytest
import uvicorn
from fastapi import FastAPI, WebSocket
from websockets.exceptions import ConnectionClosed
from websockets.frames import Frame, Opcode
from websockets.sync.client import connect

from service.server.broadcast import websocket_send
from service.server.wire import direct_writer, frame_header
from tests.service.serving import running

SIZES = (0, 1, 125, 126, 127, 65535, 65536, 70000)


@pytest.mark.parametrize("n", SIZES)
def test_the_header_is_the_one_websockets_writes(n: int) -> None:
    payload = os.urandom(n)
    assert frame_header(n) + payload == Frame(Opcode.BINARY, payload).serialize(mask=False, extensions=[])


def test_a_non_uvicorn_socket_gets_no_writer() -> None:
    class Fake:
        async def receive(self) -> None: ...

    assert direct_writer(Fake()) is None
    assert direct_writer(object()) is None


def _app(report: dict[str, object]) -> FastAPI:
    app = FastAPI()

    @app.websocket("/ws")
    async def ws(websocket: WebSocket) -> None:
        report["before accept"] = direct_writer(websocket) is not None and direct_writer(websocket)(b"x")  # type: ignore[misc]
        await websocket.accept()
        write = direct_writer(websocket)
        report["writer"] = write is not None
        assert write is not None
        payloads = [bytes([i % 256]) * n for i, n in enumerate(SIZES)]
        report["direct"] = [write(p) for p in payloads]  # the client reads them all
        send = websocket_send(websocket)
        await send(b"through websocket_send")
        await send("a text message")
        await websocket.receive()  # the client's "bye"
        await websocket.close(1000)
        report["after close"] = write(b"late")
        await asyncio.sleep(0)

    return app


def test_direct_writes_arrive_as_the_messages_they_are_and_stop_once_closed() -> None:
    report: dict[str, object] = {}
    with running(_app(report)) as addr, connect(f"ws://{addr}/ws", max_size=None, compression=None) as ws:
        got = [ws.recv(timeout=10) for _ in range(len(SIZES) + 2)]
        ws.send("bye")
        with pytest.raises(ConnectionClosed):
            ws.recv(timeout=10)
    assert report["writer"] is True
    assert report["before accept"] is False, "no direct write before the handshake"
    assert report["direct"] == [True] * len(SIZES)
    assert got[:len(SIZES)] == [bytes([i % 256]) * n for i, n in enumerate(SIZES)]
    assert got[-2:] == [b"through websocket_send", "a text message"]
    assert report["after close"] is False, "no direct write after the close"


def test_a_negotiated_extension_leaves_the_ordinary_send() -> None:
    report: dict[str, bool] = {}
    app = FastAPI()

    @app.websocket("/ws")
    async def ws(websocket: WebSocket) -> None:
        await websocket.accept()
        write = direct_writer(websocket)
        assert write is not None
        report["direct"] = write(b"compressed?")
        await websocket_send(websocket)(b"sent as usual")
        await websocket.receive()

    # deflate on: this test's own server, not serving.running's (deflate off)
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", ws_per_message_deflate=True))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started and time.monotonic() < deadline:
        time.sleep(0.02)
    try:
        host, port = sock.getsockname()
        with connect(f"ws://{host}:{port}/ws", compression="deflate") as client:
            assert client.recv(timeout=10) == b"sent as usual"
            client.send("bye")
    finally:
        server.should_exit = True
        thread.join(30)
        sock.close()
    assert report["direct"] is False
