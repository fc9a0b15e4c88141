"""A coroutine run one step by hand, the rest of it awaited in another task (``Resumed``).

Used where running a coroutine's first step at once saves a loop turn: the broadcaster's direct
sends (``broadcast.Subscriber.send_now``: a send that suspended is finished by the client's
sender task) and the ingest receive loop (``ingest._receive``: whether a message was already
buffered).
"""

from __future__ import annotations

from collections.abc import Coroutine, Generator
from typing import Any, Generic, TypeVar, cast

__all__ = ["Resumed"]

T = TypeVar("T")


class Resumed(Generic[T]):
    """The rest of a coroutine that suspended on its first step, having yielded ``yielded``:
    awaiting this resumes it in the awaiting task, as if that task had started it (what it
    yields goes to the task, e.g. a future to wait on; the task's cancellation goes into the
    coroutine) and gives the coroutine's result."""

    __slots__ = ("coro", "yielded")

    def __init__(self, coro: Coroutine[Any, Any, T], yielded: Any) -> None:
        self.coro, self.yielded = coro, yielded

    def __await__(self) -> Generator[Any, Any, T]:
        coro, value = self.coro, self.yielded
        while True:
            try:
                received = yield value
            except BaseException as exc:  # the task's cancellation (a timeout): into the coroutine
                try:
                    value = coro.throw(exc)
                except StopIteration as done:
                    return cast(T, done.value)
            else:
                try:
                    value = coro.send(received)
                except StopIteration as done:
                    return cast(T, done.value)
