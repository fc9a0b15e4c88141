"""Whether this replica can take one more ingest stream (``Headroom``): measured, not counted.

A sampler task (started by the first ingest connection, ``Headroom.start``) wakes every
``interval_s`` and records, over the last ``window_s``:

- **event-loop lag**: how late the wake-up came (ms). Every frame of every stream waits that long
  in the loop's queue, whatever else shares the core (another process, a garbage collection);
- **busy**: this process's CPU time (``time.process_time``, all threads) per wall-clock second,
  as a fraction of one core;
- **work**: the seconds the ingest pump spent on frames (``work_clock``: ``FramePump.work_s``,
  the sum of its timed stages) per wall-clock second;

and reads, at each verdict, the **wait**: the most a frame spent in the server (offered to the
pump, then processed) in the pump's rounds of the last ``window_s`` (``wait_probe``:
``FramePump.longest_wait_s``).

The rule (``verdict(streams)``): refuse (return the reason) when the largest lag in the window
exceeds ``max_lag_ms``, or when ``busy`` plus the cost of the streams admitted within the last
``window_s`` and of one more stream exceeds ``max_busy`` (0.85 of a core), or when the wait
exceeds ``max_wait_ms`` (80 ms: the admitted streams' latency is the target, send to angle frame
p99 within 100 ms; a core that other processes share, or a slower one, fills before its CPU
reads 90 %: bench/ingest.py measured p99 75 ms at 84 % busy, 111-201 ms at 86-92 %, 41-43 ms at
75-80 %; and a pause of the whole process, a garbage collection, shows here too). The ceiling
is the latency's guard, so it errs low: at 0.9 the admitted streams' p99 passed 100 ms in two
runs of four (docs/scaling.md "Ingest admission").
The recent admissions count because their load is not yet wholly in the measurement (a ramp of
new patients would otherwise all be admitted before the first is felt; each counts for the part
of the window it has not yet been in).

A stream is priced at its **marginal** cost (``cost``): the pump's measured time per frame times
the open streams' frame rate (``work / streams``), times ``overhead`` for what each frame costs
outside the pump's stages (the socket's receive and send, the landmark checks: bench/ingest.py
measured 0.24 ms of CPU a frame for 0.16 ms in the stages at 100 patients), and never more than
``busy / streams``. The pump's part is its time per frame *beyond the rounds' fixed parts*
(``marginal_ratio``: the slope of a round's time on its frames, least squares over the window's
rounds from ``round_probe``, over the average; the rig's and the extraction's calls cost about 0.5
ms a round whatever its size): with few streams a round holds a few frames, so the average frame
carries most of a call (0.5-0.8 ms a frame at 20 patients against 0.25 at 100) and a 10-a-second
ramp of new patients was refused at 60-64 % busy. The replica's whole CPU over its open streams,
the rule before that, also charged the base load (the replay stream, the sampler, the rounds' fixed
costs) to each stream: several times the marginal cost with few streams open, so a replica refused
patients while most of its core was idle (84 of 100 admitted at 70 % busy). Without a work clock,
or before the pump has timed a frame, the price is ``busy / streams``, or ``default_cost`` while no
stream is open. The price matters only for the admissions not yet felt: the ceiling and the wait
are what bound the admitted streams' latency (docs/scaling.md "Ingest admission"); the lag guard
covers a loop that stalls. A refused stream is closed with 1013 and may try again later
(docs/protocol.md).

**The first streams** (``IngestConfig.min_ingest_streams``, 8) skip that verdict, but not their
own measured cost (``own_verdict(streams)``): refuse when ``streams + 1`` streams at the
**stream price** exceed ``max_own`` (0.75 of a core: ``max_busy`` less the replica's load outside
the pump, which this rule does not read: the replay stream, the sockets, the checks, the sampler,
5-10 % of a core in bench/ingest.py). The stream price (``stream_price``) is the pump's seconds per
second per started stream over the window: ``steady_work_clock`` (``FramePump.steady_work_s``, the
time of the frames of streams past their first few, ``pump.WARM_FRAMES``) over
``steady_streams_clock`` (``FramePump.steady_streams_s``, those streams' stream-seconds); None
until the window holds 0.1 stream-seconds of them, and until then a stream counts at
``unpriced_cost`` (15 % of a core: the dearest path's, the fit's), so at most 5 streams start
before the first is measured: a burst of fit streams (a clinic's patients reconnecting to a
restarted replica; bench/ingest.py's ramp admitted 8 of 10 within the first 0.3 s once, 98 %
busy and p99 1.5 s for all of them) cannot fill the core unpriced. The body-model fit is
one of the pump's timed stages (``fit``), so a fit stream's price is what it costs: about 12 % of
a core at 30 Hz (4 ms a frame), where eight exceed a core; a rig stream costs about 1 %, so the
rule never binds on the rig path. It reads no process-wide figure: another replica in the same
process, a start-up, a garbage collection (which ``busy``, the lag and the wait show) never
refuse a first stream; the rule before, ``busy`` over the ceiling, did (docs/scaling.md "Ingest
admission"). A stream's first frames are left out because they are its start-up, not its load
(30-120 ms: extractors built, the fit's first solve, the process's lazy imports), and the open
streams not yet priced count at the others' price: in a ramp of fit streams the window's
average work would admit most of them before the first was felt. The socket's and the checks'
share (``overhead``) is left out: 0.1 ms of a fit frame's 4.
"""

from __future__ import annotations

import asyncio
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["Headroom", "HeadroomConfig"]


@dataclass(frozen=True, slots=True)
class HeadroomConfig:
    """Limits of ``Headroom`` (see module docstring); ``max_busy`` and ``max_own`` are fractions
    of one core (the process's CPU; the first streams' own price, ``Headroom.own_verdict``),
    ``overhead`` a frame's CPU over the pump's timed share of it, ``max_wait_ms`` the most a frame
    may have spent in the server lately."""

    max_lag_ms: float = 50.0
    max_busy: float = 0.85
    window_s: float = 1.0
    interval_s: float = 0.05
    default_cost: float = 0.01  # a stream's share of a core before any is measured (1 %)
    overhead: float = 1.5
    min_rounds: int = 10  # rounds in the window for ``marginal_ratio`` (fewer: the average)
    min_ratio: float = 0.2  # the marginal time per frame over the average, at least
    max_wait_ms: float = 80.0
    max_own: float = 0.75
    unpriced_cost: float = 0.15  # a first stream's share of a core until one is priced (the fit's)

    def __post_init__(self) -> None:
        if not (self.max_lag_ms > 0 and self.max_busy > 0 and self.max_wait_ms > 0 and self.max_own > 0
                and self.default_cost >= 0 and self.overhead >= 1 and self.unpriced_cost >= 0):
            raise ValueError("HeadroomConfig: max_lag_ms, max_busy, max_wait_ms, max_own > 0, default_cost "
                             "and unpriced_cost >= 0 and overhead >= 1 expected")
        if not (self.min_rounds >= 2 and 0 < self.min_ratio <= 1):
            raise ValueError("HeadroomConfig: min_rounds >= 2 and 0 < min_ratio <= 1 expected")
        if not 0 < self.interval_s < self.window_s:
            raise ValueError("HeadroomConfig: 0 < interval_s < window_s expected")


class Headroom:
    """Event-loop lag, CPU busy fraction and the pump's work over a window, and the admission
    verdict. ``cpu_clock`` and ``work_clock`` are cumulative seconds, ``wait_probe(window_s)`` the
    longest wait in seconds (tests pass doubles);
    ``record`` takes one sample (the sampler task calls it)."""

    def __init__(self, config: HeadroomConfig | None = None, *,
                 cpu_clock: Callable[[], float] = time.process_time,
                 work_clock: Callable[[], float] | None = None,
                 wait_probe: Callable[[float], float] | None = None,
                 round_probe: Callable[[float], Sequence[tuple[int, float]]] | None = None,
                 steady_work_clock: Callable[[], float] | None = None,
                 steady_streams_clock: Callable[[], float] | None = None) -> None:
        self.config = config or HeadroomConfig()
        self._cpu_clock = cpu_clock
        self.work_clock = work_clock  # the hub sets its pump's (``FramePump.work_s``)
        self.wait_probe = wait_probe  # ... and ``FramePump.longest_wait_s`` (seconds in a window)
        self.round_probe = round_probe  # ... ``FramePump.rounds_in``: (frames, seconds) per round
        self.steady_work_clock = steady_work_clock  # ... ``FramePump.steady_work_s``
        self.steady_streams_clock = steady_streams_clock  # ... ``FramePump.steady_streams_s``
        # (time, cpu s, work s, lag ms, steady work s, steady stream-seconds)
        self._samples: deque[tuple[float, float, float, float, float, float]] = deque()
        self._admitted: deque[float] = deque()  # times of recent admissions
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
            self.record(now, max(0.0, (now - due) * 1e3))

    def record(self, now: float, lag_ms: float = 0.0) -> None:
        """One sample at ``now`` (the loop's clock): the clocks' readings and the lag seen."""
        work = self.work_clock() if self.work_clock is not None else 0.0
        steady = self.steady_work_clock() if self.steady_work_clock is not None else 0.0
        streams = self.steady_streams_clock() if self.steady_streams_clock is not None else 0.0
        self._samples.append((now, self._cpu_clock(), work, lag_ms, steady, streams))
        while self._samples and self._samples[0][0] < now - self.config.window_s:
            self._samples.popleft()

    def lag_ms(self) -> float:
        """The largest event-loop lag in the window (ms; 0 before any sample)."""
        return max((sample[3] for sample in self._samples), default=0.0)

    def wait_ms(self) -> float:
        """The most a frame spent in the server in the window (ms; 0 without a probe)."""
        return self.wait_probe(self.config.window_s) * 1e3 if self.wait_probe is not None else 0.0

    def busy(self) -> float | None:
        """CPU seconds per second over the window (None before two samples)."""
        return self._rate(1)

    def work(self) -> float | None:
        """The pump's seconds on frames per second over the window (None before two samples or
        without a work clock)."""
        return self._rate(2) if self.work_clock is not None else None

    def _rate(self, k: int) -> float | None:
        if len(self._samples) < 2:
            return None
        first, last = self._samples[0], self._samples[-1]
        return (last[k] - first[k]) / (last[0] - first[0]) if last[0] > first[0] else None

    def cost(self, streams: int) -> float:
        """The expected share of a core of one more stream beside ``streams`` open ones: the
        marginal cost measured (see module docstring), capped by the average."""
        cfg, busy = self.config, self.busy()
        if busy is None or streams <= 0:
            return cfg.default_cost
        average = busy / streams
        work = self.work()
        if not work:  # no work clock, or no frame timed yet: the average, an over-estimate
            return average
        return min(average, (cfg.overhead - 1.0 + self.marginal_ratio()) * work / streams)

    def marginal_ratio(self) -> float:
        """The pump's time per frame beyond its rounds' fixed parts over its average time per
        frame, in [``min_ratio``, 1]: the least-squares slope of the window's rounds' seconds on
        their frames, over their total seconds per frame; 1 (the average) without a round probe,
        with under ``min_rounds`` rounds, or when their sizes hardly differ (a spread under one
        frame: no slope to read)."""
        cfg = self.config
        rounds = self.round_probe(cfg.window_s) if self.round_probe is not None else ()
        if len(rounds) < cfg.min_rounds:
            return 1.0
        data = np.array(rounds, dtype=np.float64)
        n, spent = data[:, 0], data[:, 1]
        if n.std() < 1.0 or spent.sum() <= 0.0:
            return 1.0
        slope = float(np.cov(n, spent, bias=True)[0, 1] / n.var())
        ratio = slope * float(n.sum()) / float(spent.sum())
        return min(1.0, max(cfg.min_ratio, ratio))

    def stream_price(self) -> float | None:
        """A started stream's share of a core: the pump's seconds on started streams' frames per
        stream-second of them over the window (None before 0.1 stream-seconds or without the
        clocks)."""
        if len(self._samples) < 2 or self.steady_streams_clock is None or self.steady_work_clock is None:
            return None
        first, last = self._samples[0], self._samples[-1]
        streams_s = last[5] - first[5]
        return (last[4] - first[4]) / streams_s if streams_s >= 0.1 else None

    def own_verdict(self, streams: int, now: float | None = None) -> str | None:
        """The rule for the first streams (module docstring): None when ``streams + 1`` streams at
        ``stream_price`` (``unpriced_cost`` before it is measured) fit within ``max_own``, else
        why not; the first stream always does; an admission is counted for ``verdict``'s
        projection."""
        cfg = self.config
        if now is None:
            now = asyncio.get_running_loop().time()
        self._recent(now)
        measured = self.stream_price()
        if streams > 0:
            price = cfg.unpriced_cost if measured is None else measured
            projected = price * (streams + 1)
            if projected > cfg.max_own:
                until = " until one is measured" if measured is None else ""
                each = f"at {100 * price:.0f} % of a core each{until}"
                return self._refuse(f"ingest is at capacity: {streams} streams {each}, "
                                    f"{100 * projected:.0f} % with this stream (limit "
                                    f"{100 * cfg.max_own:.0f} %); try again later")
        self._admitted.append(now)
        return None

    def _recent(self, now: float) -> float:
        """The admissions of the last ``window_s``, each counted for the part of the window it has
        not yet been in (its load is not yet wholly in the window's averages)."""
        window = self.config.window_s
        while self._admitted and self._admitted[0] < now - window:
            self._admitted.popleft()
        return sum(1.0 - (now - at) / window for at in self._admitted)

    def verdict(self, streams: int, now: float | None = None) -> str | None:
        """None when one more stream fits beside ``streams`` open ones, else why not (the reason a
        refused client gets); an admission is counted for the projection. ``now``: the loop's
        clock (read from the running loop when not given)."""
        cfg = self.config
        if now is None:
            now = asyncio.get_running_loop().time()
        recent = self._recent(now)
        lag = self.lag_ms()
        if lag > cfg.max_lag_ms:
            return self._refuse(f"ingest is at capacity: the server lags {lag:.0f} ms (limit "
                                f"{cfg.max_lag_ms:g} ms); try again later")
        busy = self.busy()
        if busy is not None:
            cost = self.cost(streams)
            projected = busy + cost * (recent + 1)
            if projected > cfg.max_busy:
                return self._refuse(f"ingest is at capacity: the server is {100 * busy:.0f} % busy, "
                                    f"{100 * projected:.0f} % with this stream (limit "
                                    f"{100 * cfg.max_busy:.0f} %); try again later")
        wait = self.wait_ms()
        if wait > cfg.max_wait_ms:
            return self._refuse(f"ingest is at capacity: frames wait {wait:.0f} ms in the server (limit "
                                f"{cfg.max_wait_ms:g} ms); try again later")
        self._admitted.append(now)
        return None

    def _refuse(self, reason: str) -> str:
        self.refused += 1
        return reason
