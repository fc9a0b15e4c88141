"""Fan-out of one stream's encoded frames to many WebSocket clients, latest wins.

Each client has a small bounded queue (``deque(maxlen=queue_size)``): publishing never waits,
and when a client is behind its oldest queued frame is dropped and counted. One sender task per
client drains its queue; a send that stays blocked for ``max_block_s`` (the client stopped
reading), or a client that dropped more than ``max_drop_ratio`` of the last ``drop_window``
frames, is closed with 1013 (try again later) and may reconnect. Healthy clients are never
delayed by a slow one: nothing is shared between senders but the already-encoded bytes.
``websocket_send`` is the one ``send`` a WebSocket endpoint gives ``send_loop``.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections import deque
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

from service.server.protocol import EncodedFrame, Format

__all__ = ["Broadcaster", "ClientStats", "Send", "Subscriber", "websocket_send"]

CLOSE_TRY_AGAIN = 1013
RECANCEL_S = 0.05  # ``Broadcaster.cancel``: a task that ran on after cancel() is cancelled again after this
Send = Callable[[bytes | str], Awaitable[None]]


class _Socket(Protocol):
    async def send_bytes(self, data: bytes) -> None: ...
    async def send_text(self, data: str) -> None: ...


def websocket_send(websocket: _Socket) -> Send:
    """``send(message)`` for ``websocket``: bytes as a binary message, text as a text message."""

    async def send(message: bytes | str) -> None:
        if isinstance(message, bytes):
            await websocket.send_bytes(message)
        else:
            await websocket.send_text(message)

    return send


@dataclass(slots=True)
class ClientStats:
    sent: int = 0
    dropped: int = 0
    recent: deque[bool] = field(default_factory=lambda: deque(maxlen=120))  # True = dropped


class Subscriber:
    """One client's queue; the WebSocket endpoint runs ``send_loop`` for it."""

    def __init__(self, fmt: Format, queue_size: int) -> None:
        self.format: Format = fmt
        self.queue: deque[bytes | str] = deque(maxlen=queue_size)
        self.wakeup = asyncio.Event()
        self.stats = ClientStats()
        self.hello: str | None = None  # sent before anything queued; never dropped
        self.urgent: deque[bytes | str] = deque()  # sent after the hello, before the queue; never dropped
        self.closed_reason = ""  # set when the client must be closed with 1013 (too slow)
        self.ended = ""  # set when the stream itself ended (close with 1001 after the queue)

    def greet(self, hello: str) -> None:
        """Send ``hello`` next, ahead of the queue; frames of an older layout are discarded."""
        self.queue.clear()
        self.hello = hello
        self.wakeup.set()

    def tell(self, message: bytes | str) -> None:
        """Send ``message`` ahead of the queued frames and never drop it (an ``error`` for a refused
        frame: the caller bounds how many it tells, e.g. one per client message)."""
        self.urgent.append(message)
        self.wakeup.set()

    def offer(self, message: bytes | str) -> None:
        dropped = len(self.queue) == self.queue.maxlen
        self.queue.append(message)
        if dropped:
            self.stats.dropped += 1
        self.stats.recent.append(dropped)
        self.wakeup.set()


class Broadcaster:
    """Holds the subscribers of one stream; ``publish`` is called from the stream's pump task."""

    def __init__(self, *, queue_size: int = 4, max_block_s: float = 2.0, max_drop_ratio: float = 0.8,
                 drop_window: int = 120) -> None:
        self.queue_size = queue_size
        self.max_block_s = max_block_s
        self.max_drop_ratio = max_drop_ratio
        self.drop_window = drop_window
        self.subscribers: set[Subscriber] = set()
        self.published = 0
        self.closed_slow = 0

    @property
    def wants_json(self) -> bool:
        return any(s.format == "json" for s in self.subscribers)

    def subscribe(self, fmt: Format) -> Subscriber:
        sub = Subscriber(fmt, self.queue_size)
        self.subscribers.add(sub)
        return sub

    def unsubscribe(self, sub: Subscriber) -> None:
        self.subscribers.discard(sub)

    def publish(self, frame: EncodedFrame) -> None:
        """Queue ``frame`` for every subscriber (never waits)."""
        self.published += 1
        for sub in self.subscribers:
            sub.offer(frame.for_format(sub.format))

    def announce(self, hello: str) -> None:
        """A (new) hello for every subscriber, sent before any frame; queued frames are dropped."""
        for sub in self.subscribers:
            sub.greet(hello)

    def end(self, reason: str) -> None:
        """The stream is gone: every subscriber is closed (1001) once its queue is sent."""
        for sub in self.subscribers:
            sub.ended = reason
            sub.wakeup.set()

    def _too_many_drops(self, sub: Subscriber) -> bool:
        recent = sub.stats.recent
        return len(recent) >= self.drop_window and sum(recent) > self.max_drop_ratio * len(recent)

    async def send_loop(self, sub: Subscriber, send: Send) -> None:
        """Send ``sub``'s queue through ``send(message)`` until cancelled or the client is too slow.

        Returns with ``sub.closed_reason`` set when the client must be closed with 1013.
        """
        while True:
            await sub.wakeup.wait()
            sub.wakeup.clear()
            while sub.queue or sub.urgent or sub.hello is not None:
                if sub.hello is not None:
                    message: bytes | str = sub.hello
                    sub.hello = None
                elif sub.urgent:
                    message = sub.urgent.popleft()
                else:
                    message = sub.queue.popleft()
                try:  # asyncio.timeout, not wait_for: no task per send (3.11's wait_for makes one)
                    async with asyncio.timeout(self.max_block_s):
                        await send(message)
                except TimeoutError:
                    sub.closed_reason = f"client did not read for {self.max_block_s:g} s"
                    self.closed_slow += 1
                    return
                sub.stats.sent += 1
            if sub.ended:
                return
            if self._too_many_drops(sub):
                sub.closed_reason = (f"client dropped {sum(sub.stats.recent)} of the last "
                                     f"{len(sub.stats.recent)} frames")
                self.closed_slow += 1
                return

    @staticmethod
    async def cancel(task: asyncio.Task[Any]) -> None:
        """Cancel ``task`` and return once it has ended, cancelling again while it runs on.

        One ``cancel()`` is not enough on Python 3.11: ``asyncio.wait_for`` (every send of
        ``send_loop`` goes through one) returns the result of an awaitable that completed just
        as the cancellation landed and drops the cancellation (CPython gh-86296, fixed in 3.12),
        so ``await task`` could wait for ever on a sender that went back to waiting for frames.
        As ``service.server.streams._stop``: loop until the task is done. The task's own error is
        retrieved and dropped; a cancellation of the caller is not swallowed.
        """
        while not task.done():
            task.cancel()
            await asyncio.wait({task}, timeout=RECANCEL_S)  # returns as soon as the task is done
        if not task.cancelled():
            with contextlib.suppress(Exception):
                task.exception()  # retrieved: not logged as never retrieved
