"""Fan-out of one stream's encoded frames to many WebSocket clients, latest wins.

Each client has a small bounded queue (``deque(maxlen=queue_size)``): publishing never waits,
and when a client is behind its oldest queued frame is dropped and counted. One sender task per
client drains its queue; a send that stays blocked for ``max_block_s`` (the client stopped
reading), or a client that dropped more than ``max_drop_ratio`` of the last ``drop_window``
frames, is closed with 1013 (try again later) and may reconnect. Healthy clients are never
delayed by a slow one: nothing is shared between senders but the already-encoded bytes.
``websocket_send`` is the one ``send`` a WebSocket endpoint gives ``send_loop``.

Direct sends: a frame published to a client whose sender is idle (waiting, nothing queued) is
written by ``publish`` itself, without waking the sender task: the ASGI send of a writable
socket completes without suspending, so the frame is on the wire before the next client's turn
(one task switch less per client and frame, which is most of the fan-out's cost besides the
socket write). A send that does suspend (the socket's buffer is full) is handed, half done, to
the client's sender task, which finishes it under the ``max_block_s`` timeout as any other
send; the frames that follow queue behind it. A ``send`` given to ``send_loop`` must therefore
not depend on the task it runs in (a WebSocket's ``send_bytes``/``send_text`` do not).
"""

from __future__ import annotations

import asyncio
import contextlib
from collections import deque
from collections.abc import Awaitable, Callable, Coroutine
from dataclasses import dataclass, field
from typing import Any, Protocol

from service.server.protocol import EncodedFrame, Format
from service.server.resumed import Resumed

__all__ = ["Broadcaster", "ClientStats", "Send", "Subscriber", "websocket_send"]

CLOSE_TRY_AGAIN = 1013
RECANCEL_S = 0.05  # ``Broadcaster.cancel``: a task that ran on after cancel() is cancelled again after this
Send = Callable[[bytes | str], Coroutine[Any, Any, None]]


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
    recent_dropped: int = 0  # how many of ``recent`` are True

    def note(self, dropped: bool) -> None:
        """One frame offered: ``dropped`` if it pushed an older one out of the queue."""
        recent = self.recent
        if len(recent) == recent.maxlen and recent[0]:
            self.recent_dropped -= 1
        recent.append(dropped)
        self.recent_dropped += dropped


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
        self.send: Send | None = None  # the sender's, while it waits with nothing to send (module doc)
        self.rest: Resumed[None] | None = None  # a direct send that suspended: its sender finishes it first
        self.failed: Exception | None = None  # a direct send's error: its sender raises it

    @property
    def idle(self) -> bool:
        """Whether a frame may be sent directly: the sender waits and nothing is before it."""
        return (self.send is not None and not self.queue and not self.urgent and self.hello is None
                and self.rest is None and self.failed is None and not self.ended)

    def send_now(self, message: bytes | str) -> None:
        """Send ``message`` from here (the client is ``idle``); what cannot finish at once is
        left to the sender (``rest``), as is an error (``failed``)."""
        assert self.send is not None
        coro = self.send(message)
        try:
            yielded = coro.send(None)
        except StopIteration:
            self.stats.sent += 1
            self.stats.note(False)
            return
        except Exception as exc:  # e.g. the client went away: its sender ends with it
            self.failed = exc
        else:
            self.rest = Resumed(coro, yielded)
        self.stats.note(False)
        self.wakeup.set()

    def greet(self, hello: str, *, keep_queue: bool = False) -> None:
        """Send ``hello`` next, ahead of the queue; frames of an older layout are discarded, unless
        ``keep_queue`` (the same layout announced again: its queued frames are still good)."""
        if not keep_queue:
            self.queue.clear()
        self.hello = hello
        self.wakeup.set()

    def tell(self, message: bytes | str) -> None:
        """Send ``message`` ahead of the queued frames and never drop it (an ``error`` for a refused
        frame: the caller bounds how many it tells, e.g. one per client message)."""
        self.urgent.append(message)
        self.wakeup.set()

    def offer(self, message: bytes | str) -> None:
        """Queue ``message``; the oldest queued one is dropped (and counted) when the queue is full."""
        dropped = len(self.queue) == self.queue.maxlen
        self.queue.append(message)
        if dropped:
            self.stats.dropped += 1
        self.stats.note(dropped)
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
        self._json = 0  # subscribers that take JSON
        self.published = 0
        self.closed_slow = 0

    @property
    def wants_json(self) -> bool:
        """Whether a subscriber takes JSON (asked once per frame: counted, not searched)."""
        return self._json > 0

    def subscribe(self, fmt: Format) -> Subscriber:
        sub = Subscriber(fmt, self.queue_size)
        self.subscribers.add(sub)
        self._json += fmt == "json"
        return sub

    def unsubscribe(self, sub: Subscriber) -> None:
        if sub in self.subscribers:
            self.subscribers.remove(sub)
            self._json -= sub.format == "json"

    def publish(self, frame: EncodedFrame) -> None:
        """Send ``frame`` to every idle subscriber and queue it for the others (never waits)."""
        self.published += 1
        for sub in self.subscribers:
            message = frame.for_format(sub.format)
            if sub.idle:
                sub.send_now(message)
            else:
                sub.offer(message)

    def announce(self, hello: str, *, keep_queue: bool = False) -> None:
        """A (new) hello for every subscriber, sent before any frame; queued frames are dropped,
        unless ``keep_queue`` (``Subscriber.greet``)."""
        for sub in self.subscribers:
            sub.greet(hello, keep_queue=keep_queue)

    def end(self, reason: str) -> None:
        """The stream is gone: every subscriber is closed (1001) once its queue is sent."""
        for sub in self.subscribers:
            sub.ended = reason
            sub.wakeup.set()

    def _too_many_drops(self, sub: Subscriber) -> bool:
        stats = sub.stats
        n = len(stats.recent)
        return n >= self.drop_window and stats.recent_dropped > self.max_drop_ratio * n

    async def send_loop(self, sub: Subscriber, send: Send) -> None:
        """Send ``sub``'s queue through ``send(message)`` until cancelled or the client is too slow.

        Returns with ``sub.closed_reason`` set when the client must be closed with 1013; raises
        what a send raised (a direct one's too).
        """
        try:
            while True:
                sub.send = send  # idle: publish may send directly (module doc)
                await sub.wakeup.wait()
                sub.send = None
                sub.wakeup.clear()
                if not await self._drain(sub, send):
                    return
                if sub.ended:
                    return
                if self._too_many_drops(sub):
                    sub.closed_reason = (f"client dropped {sub.stats.recent_dropped} of the last "
                                         f"{len(sub.stats.recent)} frames")
                    self.closed_slow += 1
                    return
        finally:
            sub.send = None

    async def _drain(self, sub: Subscriber, send: Send) -> bool:
        """Finish a direct send, then send the hello, the urgent messages and the queue; False when
        a send stayed blocked for ``max_block_s`` (``sub.closed_reason`` says so)."""
        if sub.failed is not None:
            failed, sub.failed = sub.failed, None
            raise failed
        while sub.rest is not None or sub.queue or sub.urgent or sub.hello is not None:
            pending: Awaitable[None]
            if sub.rest is not None:
                pending, sub.rest = sub.rest, None
            elif sub.hello is not None:
                pending, sub.hello = send(sub.hello), None
            elif sub.urgent:
                pending = send(sub.urgent.popleft())
            else:
                pending = send(sub.queue.popleft())
            try:  # asyncio.timeout, not wait_for: no task per send (3.11's wait_for makes one)
                async with asyncio.timeout(self.max_block_s):
                    await pending
            except TimeoutError:
                sub.closed_reason = f"client did not read for {self.max_block_s:g} s"
                self.closed_slow += 1
                return False
            sub.stats.sent += 1
        return True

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
