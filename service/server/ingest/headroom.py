"""Whether this replica can take one more ingest stream (``Headroom``): measured, not counted.

A sampler task (started by the first ingest connection, ``Headroom.start``) wakes every
``interval_s`` and records two things over the last ``window_s``:

- **event-loop lag**: how late the wake-up came (ms). Every frame of every stream waits that long
  in the loop's queue, whatever else shares the core (another process, a garbage collection);
- **busy**: this process's CPU time (``time.process_time``, all threads) per wall-clock second,
  as a fraction of one core.

``verdict(streams)`` refuses (returns the reason) when the largest lag in the window exceeds
``max_lag_ms``, or when ``busy`` plus the expected cost of the streams admitted within the last
``window_s`` (their load is not yet wholly in the measurement: a ramp of new patients would
otherwise all be admitted before the first is felt; each counts for the part of the window it
has not yet been in) and of one more stream exceeds ``max_busy``. A stream's
expected cost is ``busy`` over the streams open (an over-estimate: it charges the replica's
own base load to them), or ``default_cost`` while none is. The admitted streams then keep a
bounded latency: a refused one is closed with 1013 and may try again later (docs/protocol.md).
"""

from __future__ import annotations

import asyncio
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

__all__ = ["Headroom", "HeadroomConfig"]


@dataclass(frozen=True, slots=True)
class HeadroomConfig:
    """Limits of ``Headroom`` (see module docstring); ``max_busy`` is a fraction of one core."""

    max_lag_ms: float = 50.0
    max_busy: float = 0.75
    window_s: float = 1.0
    interval_s: float = 0.05
    default_cost: float = 0.01  # a stream's share of a core before any is measured (1 %)

    def __post_init__(self) -> None:
        if not (self.max_lag_ms > 0 and self.max_busy > 0 and self.default_cost >= 0):
            raise ValueError("HeadroomConfig: max_lag_ms, max_busy > 0 and default_cost >= 0 expected")
        if not 0 < self.interval_s < self.window_s:
            raise ValueError("HeadroomConfig: 0 < interval_s < window_s expected")


class Headroom:
    """Event-loop lag and CPU busy fraction over a window, and the admission verdict."""

    def __init__(self, config: HeadroomConfig | None = None, *,
                 cpu_clock: Callable[[], float] = time.process_time) -> None:
        self.config = config or HeadroomConfig()
        self._cpu_clock = cpu_clock
        self._samples: deque[tuple[float, float, float]] = deque()  # (loop time, cpu s, lag ms)
        self._admitted: deque[float] = deque()  # loop times of recent admissions
        self._task: asyncio.Task[None] | None = None
        self.refused = 0

    def start(self) -> None:
        """Start the sampler on the running loop (once; again if its loop has gone)."""
        loop = asyncio.get_running_loop()
        if self._task is None or self._task.done() or self._task.get_loop() is not loop:
            self._samples.clear()
            self._task = loop.create_task(self._sample(), name="ingest headroom")

    async def _sample(self) -> None:
        loop = asyncio.get_running_loop()
        interval = self.config.interval_s
        while True:
            due = loop.time() + interval
            await asyncio.sleep(interval)
            now = loop.time()
            self._samples.append((now, self._cpu_clock(), max(0.0, (now - due) * 1e3)))
            while self._samples and self._samples[0][0] < now - self.config.window_s:
                self._samples.popleft()

    def lag_ms(self) -> float:
        """The largest event-loop lag in the window (ms; 0 before any sample)."""
        return max((lag for _, _, lag in self._samples), default=0.0)

    def busy(self) -> float | None:
        """CPU seconds per second over the window (None before two samples)."""
        if len(self._samples) < 2:
            return None
        (t0, c0, _), (t1, c1, _) = self._samples[0], self._samples[-1]
        return (c1 - c0) / (t1 - t0) if t1 > t0 else None

    def verdict(self, streams: int) -> str | None:
        """None when one more stream fits beside ``streams`` open ones, else why not (the reason a
        refused client gets); an admission is counted for the projection."""
        cfg = self.config
        now = asyncio.get_running_loop().time()
        while self._admitted and self._admitted[0] < now - cfg.window_s:
            self._admitted.popleft()
        lag = self.lag_ms()
        if lag > cfg.max_lag_ms:
            return self._refuse(f"ingest is at capacity: the server lags {lag:.0f} ms (limit "
                                f"{cfg.max_lag_ms:g} ms); try again later")
        busy = self.busy()
        if busy is not None:
            cost = busy / streams if streams else cfg.default_cost
            # an admission's load shows in the window's average as the window moves past it
            recent = sum(1.0 - (now - at) / cfg.window_s for at in self._admitted)
            projected = busy + cost * (recent + 1)
            if projected > cfg.max_busy:
                return self._refuse(f"ingest is at capacity: the server is {100 * busy:.0f} % busy, "
                                    f"{100 * projected:.0f} % with this stream (limit "
                                    f"{100 * cfg.max_busy:.0f} %); try again later")
        self._admitted.append(now)
        return None

    def _refuse(self, reason: str) -> str:
        self.refused += 1
        return reason
