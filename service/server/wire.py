"""Binary WebSocket messages written straight to the socket's transport (``direct_writer``).

Every angle frame a client gets passes, on the usual path, through Starlette's
``WebSocket.send_bytes``, its exception-handling ``send`` wrappers, uvicorn's ASGI ``send`` (an
``asyncio.Event`` wait) and the websockets library's frame objects before one
``transport.write``: about half of a frame's send cost on a loaded server (bench/ingest.py,
100 patients: some 13-20 microseconds of the 30-45 a publish takes, the rest the write itself).
For uvicorn's ``websockets-sansio`` protocol (its default ``--ws``) ``direct_writer`` gives a
``write(data) -> bool`` that frames ``data`` itself, as websockets serialises a server's
unfragmented binary frame (FIN, opcode 2, the 7/16/64-bit length, no mask), and writes it in one
``transport.write``: the same bytes on the wire. It writes only while the ordinary send would
write at once and nothing else: the handshake done, no close sent or received, the connection
open, no extension negotiated (per-message deflate would compress), nothing else waiting to be
written, the transport writable (not paused by backpressure) and not closing; else it returns
False and the caller sends as usual (which then waits, raises or closes as it always did).
Any other server, or another uvicorn protocol, gets None: the usual path only.

It reaches uvicorn's protocol object through Starlette's ``WebSocket._receive`` (uvicorn's bound
``receive``, unwrapped by Starlette's middleware, which wraps ``send``): checked by type, so a
Starlette or uvicorn that does this differently falls back to the usual path.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

__all__ = ["direct_writer", "frame_header"]

_HEADERS = [bytes((0x82, n)) for n in range(126)]  # FIN + binary, 7-bit length, no mask


def frame_header(n: int) -> bytes:
    """The header of an unmasked, unfragmented binary frame of ``n`` payload bytes (RFC 6455 5.2)."""
    if n < 126:
        return _HEADERS[n]
    if n < 65536:
        return b"\x82\x7e" + n.to_bytes(2, "big")
    return b"\x82\x7f" + n.to_bytes(8, "big")


def _sansio() -> tuple[Any, Any, Any] | None:
    """uvicorn's websockets-sansio protocol class, websockets' OPEN state and Starlette's CONNECTED
    (None where one is missing)."""
    try:
        from starlette.websockets import WebSocketState
        from uvicorn.protocols.websockets.websockets_sansio_impl import WebSocketsSansIOProtocol
        from websockets.protocol import State
    except ImportError:  # pragma: no cover - another server or versions without them
        return None
    return WebSocketsSansIOProtocol, State.OPEN, WebSocketState.CONNECTED


_KINDS = _sansio()


def direct_writer(websocket: object) -> Callable[[bytes], bool] | None:
    """``write(data)`` for ``websocket`` (a Starlette WebSocket served by uvicorn's websockets-sansio):
    writes ``data`` as one binary message and returns True, or returns False having written
    nothing (module docstring); None for any other WebSocket."""
    if _KINDS is None:  # pragma: no cover
        return None
    kind, opened, connected = _KINDS
    proto: Any = getattr(getattr(websocket, "_receive", None), "__self__", None)
    if type(proto) is not kind:
        return None
    conn: Any = getattr(proto, "conn", None)
    if conn is None or not all(hasattr(conn, a) for a in ("state", "extensions", "writes")):
        return None  # pragma: no cover - a websockets release that keeps these elsewhere

    def write(data: bytes) -> bool:
        transport = proto.transport
        if (getattr(websocket, "application_state", None) is not connected
                or not proto.writable.is_set() or proto.close_sent or proto.disconnected
                or not proto.handshake_complete or proto.initial_response is not None
                or conn.state is not opened or conn.extensions or conn.writes
                or conn.expect_continuation_frame or transport.is_closing()):
            return False
        transport.write(frame_header(len(data)) + data)
        return True

    return write
