"""``WS /ws/ingest``: frames from elsewhere, rotations or landmarks (docs/protocol.md "Ingest").

- The connection opens with a JSON ``hello`` that declares its layout (``hello.parse_hello``),
  is answered with ``ready`` (or an ``error`` and a close with 1008), and becomes a live stream
  (``LiveStream(reader=None)`` in ``runtime.streams``) that viewers watch on
  ``/ws/streams/{id}``. It is removed, and its viewers sent an ``end``, when the connection closes.
- Then one msgpack frame per message, checked by ``decoders.RotationDecoder`` /
  ``LandmarkDecoder``; a bad frame is answered with ``{"type": "error", "seq": n, "reason": ...}``
  and counted (every one: the next message is read once the error has left the queue), and the
  connection stays up. ``seq`` is the server's count of the client's messages after the hello
  (from 0, text messages included), so a message that cannot be parsed at all has one too. A
  message over the size limit closes it with 1009.
- Kind ``landmarks`` (a browser running MediaPipe itself) goes through the server's body-model
  fit when the hello gives ``image_size`` (one ``BodyFitter`` per connection), as the server's own
  camera does, else through the landmark rig (the ``ready`` says which and why: ``method``,
  ``method_reason``); the angle frames come back on the same socket (it is a subscriber of its
  own stream). Frames are checked here, each in order (``LandmarkDecoder.check``), and
  processed latest-wins by the hub's ``pump.FramePump`` (the rig batched across streams, the fit,
  extraction, publishing): a frame replaced by a newer one before it was processed is skipped and
  counted. Both kinds get an ``ack`` with counters (``skipped`` among them) at most once per
  ``ack_interval_s`` when something changed (``link.run_link``).
- A new connection is admitted only while the replica has headroom (``IngestHub.admission``,
  ``headroom.Headroom``), else refused with an ``error`` and 1013 "ingest is at capacity: ...".
- An invite's connection may send ``{"type": "finish"}`` (text, the patient's "Finish" button):
  its session is stopped and summarised and the connection closed with 1000. Without it, a closed
  connection leaves the session waiting for the same invite to reconnect (``link`` module).
- The connection follows its grant (``link.run_link``): a revoked key or an expired or revoked
  invite closes it within a second, with an ``error`` giving the reason and 1008.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Coroutine
from typing import Any, TypeVar, cast

from fastapi import APIRouter, WebSocket

from service.server.broadcast import CLOSE_TRY_AGAIN, Subscriber
from service.server.ingest.decoders import FrameError, LandmarkDecoder, RotationDecoder
from service.server.ingest.hello import HelloError, parse_hello
from service.server.ingest.link import (
    HubDep,
    IngestHub,
    Outcome,
    delivered,
    finish,
    is_finish,
    link_for,
    ready_message,
    receive_hello,
    receive_message,
    refuse,
    reject,
    run_link,
    stream_extractor,
)
from service.server.ingest.pump import Slot
from service.server.live import LiveStream
from service.server.resumed import Resumed

__all__ = ["router", "serve_ingest"]

log = logging.getLogger("jointangles.ingest")
T = TypeVar("T")

router = APIRouter()


@router.websocket("/ws/ingest")
async def ws_ingest(websocket: WebSocket, hub: HubDep, ticket: str | None = None) -> None:
    await serve_ingest(hub, websocket, ticket)


async def serve_ingest(hub: IngestHub, websocket: WebSocket, ticket: str | None) -> None:
    """``WS /ws/ingest`` (see module docstring and docs/protocol.md "Ingest")."""
    access = await hub.authorize(websocket, ticket, "ingest")
    if access is None:
        return
    cfg, rt = hub.config, hub.runtime
    await websocket.accept()
    try:
        refused = hub.admission()
        if refused is not None:
            raise HelloError(refused, CLOSE_TRY_AGAIN)
        text = await receive_hello(websocket, cfg, cfg.max_message_bytes)
        if text is None:
            return
        setup = parse_hello(text, max_segments=cfg.max_segments)
        stream_id = await hub.claim(setup.name, "ingest")
    except HelloError as exc:
        await refuse(websocket, exc.code, str(exc))
        return
    stream = LiveStream(stream_id, None, extractor=stream_extractor(rt))
    link = link_for(setup.kind, stream_id, access)
    decoder: RotationDecoder | LandmarkDecoder = (
        LandmarkDecoder(setup.info, fit=setup.method == "fit") if setup.kind == "landmarks"
        else RotationDecoder(setup.info))
    # landmark clients get their own angle frames back: they subscribe to their stream
    sub = stream.broadcaster.subscribe("msgpack") if setup.kind == "landmarks" else Subscriber("msgpack", 16)

    def reject_late(seq: int, reason: str) -> None:  # the rig refused a frame that passed its checks
        link.accepted -= 1
        reject(link, sub, seq, reason)

    fit = decoder.fit if isinstance(decoder, LandmarkDecoder) and decoder.fitter is not None else None
    link.slot = hub.pump.open(Slot(stream=stream, fit=fit, reject=reject_late,
                                   processed=link.handle_s.append))
    hub.register(link, stream)
    log.info("ingest %s (%s%s, table %s) opened by %s", stream_id, setup.kind,
             f" by the {setup.method}" if setup.method else "", setup.table.id, access.actor)

    async def receive_loop() -> Outcome:
        while True:
            message, buffered = await _receive(receive_message(websocket, cfg.max_message_bytes))
            if message is None or isinstance(message, tuple):
                return message
            seq = link.received
            link.received += 1
            if isinstance(message, str) and is_finish(message):  # the patient's "Finish" button
                refused = finish(rt, link)
                if refused is None:
                    return (1000, "session finished")
                await delivered(sub, reject(link, sub, seq, refused))
                continue
            try:
                checked = (decoder.check(message) if isinstance(decoder, LandmarkDecoder)
                           else decoder.decode(message))
            except FrameError as exc:
                await delivered(sub, reject(link, sub, seq, str(exc)))
                continue
            except Exception:  # a bug, not the client's fault: say so, log it, keep the stream
                log.exception("ingest %s: frame %d could not be processed", stream_id, seq)
                await delivered(sub, reject(link, sub, seq, "server error while processing this frame"))
                continue
            link.accepted += 1
            link.repaired = decoder.repaired
            assert link.slot is not None
            hub.pump.offer(link.slot, seq, checked)  # latest wins: a frame still waiting is skipped
            if buffered:  # received without suspending: let the senders (ours and every other
                await asyncio.sleep(0)  # connection's) run between frames of a client's backlog

    try:
        await websocket.send_text(ready_message(setup.kind, stream, setup.info, setup.table,
                                                cfg.max_message_bytes, cfg.ack_interval_s,
                                                method=setup.method, method_reason=setup.method_reason,
                                                notice=setup.notice))
        await run_link(websocket, link, sub, stream.broadcaster, receive_loop, cfg.ack_interval_s, hub=hub)
    except Exception:  # the client went away mid-send, or a bug: log, never take the server down
        log.debug("ingest %s ended with an exception", stream_id, exc_info=True)
    finally:
        stream.broadcaster.unsubscribe(sub)
        hub.unregister(link, stream)
        log.info("ingest %s closed: %d frames, %d rejected", stream_id, link.accepted, link.rejected)


async def _receive(coro: Coroutine[Any, Any, T]) -> tuple[T, bool]:
    """``(await coro, whether it completed without suspending)``: a message that was already
    buffered is received without the event loop running anything else, one that had to be
    waited for only after the loop ran what was ready; so the receive loop yields after the
    first kind only (one loop turn less per frame of a client that sends in real time)."""
    try:
        yielded = coro.send(None)
    except StopIteration as done:
        return cast(T, done.value), True
    return await Resumed(coro, yielded), False
