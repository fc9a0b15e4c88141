"""Processing of the ingest streams' frames that degrades to latest-wins, in batches (``FramePump``).

A connection's receive loop checks every message in order (``decoders``: every refused frame is
answered) and hands the checked frame to ``FramePump.offer``. The pump keeps a short queue per
stream (``Slot``, at most ``QUEUE`` frames): a frame that has waited longer than ``MAX_AGE_S``
while a newer one of its stream waits, or that is pushed out of a full queue, is skipped and
counted (``Slot.skipped``). A client sending in real time, or a short burst, has every frame
processed; under overload each stream's newest frame is, so a patient's feedback stays fresh and
nothing queues without bound.

One task (per ``IngestHub``) processes what is waiting: the landmark rig of every waiting rig
frame of every stream in one vectorised call (``core.rig.landmark_rig.rig_rotations`` on
``[n, 33, 3]``); then, in waves (every stream's first waiting frame, then every second one: a
stream's frames stay in order), the body-model fit where a stream uses it, the extraction of
the wave's frames in one call (``core.multistream.update_many``: every stream's raw and filtered
extractors as one stacked step, each stream's own result), and stream by stream encoding and
publishing (``LiveStream.process`` with those angles, which also feeds a session's recorder: a
recording lacks the skipped frames, and their times show the gap). A frame whose stream must
first build its extractors (its first, a new layout) is extracted by ``process`` itself. It
yields to the event loop every ``YIELD_S`` of work, so the senders and receivers of every
connection keep running, and starts a round at most every ``batch_interval(streams open)``
(0.5 ms per open stream, at least 4 and at most 30 ms): a frame that arrives sooner after
the last round waits for the rest of that time, so that a busy server rigs and extracts many
frames in one call (each call costs a fixed part, the rig about 0.35 ms and the extraction
about 0.3 ms, and then 0.01 and 0.035 ms per frame: 90 frames a round at 100 streams of 30 Hz
instead of 60 with at most 20 ms save about 0.01 ms a frame, for 5 ms more latency on average;
and admission prices a stream by the pump's time per frame, ``work_s``, so the rounds' fixed
parts are a stream's cost too). Two more clocks price a stream as it runs once started
(``Headroom.own_verdict``): ``steady_work_s``, the seconds on the frames of streams past their
first ``WARM_FRAMES`` (a stream's first frames cost 30-120 ms: its extractors built, the fit's
first solve, the process's lazy imports; a fit frame then costs 3-5 ms), and
``steady_streams_s``, the seconds those streams have been open since (stream-seconds).
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import cast

import numpy as np
from numpy.typing import NDArray

from core.extractor import AngleExtractor, AngleFrame
from core.multistream import update_many
from core.rig.landmark_rig import rig_confidence, rig_rotations
from service.frames import Float, RotationFrame
from service.server.ingest.decoders import FrameError, LandmarkInput, degenerate_reason
from service.server.live import LiveStream

__all__ = ["BATCH_MAX_S", "BATCH_PER_STREAM_S", "BATCH_S", "MAX_AGE_S", "QUEUE", "WARM_FRAMES", "YIELD_S",
           "FramePump", "Slot", "batch_interval"]

log = logging.getLogger("jointangles.ingest")

YIELD_S = 0.002  # the pump yields to the event loop after this much work
BATCH_S = 0.004  # a batch starts at least this long after the previous one started (frames gather)
BATCH_PER_STREAM_S = 0.0005  # ... and longer with more streams open: 10 ms for 20,
BATCH_MAX_S = 0.030  # at most this long (from 60 streams on)
QUEUE = 8  # frames waiting per stream at most (a full queue drops its oldest)
MAX_AGE_S = 0.1  # a frame that waited longer is skipped when a newer one of its stream waits
WARM_FRAMES = 5  # a stream's first frames processed (its start-up) are not in the steady clocks
Pending = RotationFrame | LandmarkInput


@dataclass(slots=True, eq=False)
class Slot:
    """One stream's place in the pump: the frames waiting as ``(seq, offered at, frame)`` (``seq``:
    the client's message number), what became of the others.

    ``reject(seq, reason)`` answers a frame that fails after its checks (degenerate landmarks for
    the rig); ``processed`` is called with each frame's processing time (seconds).
    """

    stream: LiveStream
    fit: Callable[[LandmarkInput], RotationFrame] | None
    reject: Callable[[int, str], None]
    processed: Callable[[float], None]
    waiting: deque[tuple[int, float, Pending]] = field(default_factory=deque)
    skipped: int = 0
    frames: int = 0  # processed
    closed: bool = False

    def fresh(self, now: float) -> list[tuple[int, Pending]]:
        """Take the frames to process now: the newest, and those before it that are not stale."""
        waiting, self.waiting = self.waiting, deque()
        if not waiting:
            return []
        *older, (seq, _, newest) = waiting
        out = [(s, frame) for s, at, frame in older if now - at <= MAX_AGE_S]
        self.skipped += len(older) - len(out)
        return [*out, (seq, newest)]


class FramePump:
    """One slot per stream and the task that processes them (see module docstring)."""

    def __init__(self) -> None:
        self._ready: dict[Slot, None] = {}  # slots with a frame waiting, in arrival order
        self._open: set[Slot] = set()
        self._wakeup: asyncio.Event | None = None
        self._task: asyncio.Task[None] | None = None
        self.batches = 0
        self.frames = 0
        #: seconds spent per stage (bench/ingest.py reads them): the rig, the fit, the extraction,
        #: the rest of ``LiveStream.process`` (encoding, publishing, sending, listeners)
        self.stage_s = {"rig": 0.0, "fit": 0.0, "extract": 0.0, "publish": 0.0}
        #: the last rounds, as (``time.monotonic()`` at the round's end, the seconds its oldest frame
        #: spent in the server: from ``offer`` to that end, its frames, the seconds its stages
        #: took); admission reads how long frames wait and what a frame costs beyond a round's
        #: fixed parts (``Headroom``)
        self.rounds: deque[tuple[float, float, int, float]] = deque(maxlen=512)
        self._steady_work_s = 0.0
        self._steady: set[Slot] = set()  # open slots past their first ``WARM_FRAMES``
        self._streams_s = 0.0  # stream-seconds of ``_steady`` up to ``_streams_at`` (monotonic)
        self._streams_at = time.monotonic()

    def work_s(self) -> float:
        """Seconds spent on frames so far, all stages (admission's work clock, ``Headroom``)."""
        return sum(self.stage_s.values())

    def steady_work_s(self) -> float:
        """Seconds spent so far on the frames of streams past their first ``WARM_FRAMES`` (the
        stages' time of each, the rig's round shared among its frames)."""
        return self._steady_work_s

    def steady_streams_s(self) -> float:
        """Stream-seconds so far of the streams past their first ``WARM_FRAMES``, from then until
        they closed or now (``steady_work_s`` over it: the pump's seconds per second per stream)."""
        return self._streams_s + len(self._steady) * (time.monotonic() - self._streams_at)

    def _steady_change(self, slot: Slot, steady: bool) -> None:
        now = time.monotonic()
        self._streams_s += len(self._steady) * (now - self._streams_at)
        self._streams_at = now
        if steady:
            self._steady.add(slot)
        else:
            self._steady.discard(slot)

    def longest_wait_s(self, window_s: float) -> float:
        """The most seconds a frame spent in the server (offered to processed, skipped ones too)
        in the rounds that ended within the last ``window_s`` (0 when none did)."""
        since = time.monotonic() - window_s
        return max((wait for end, wait, _, _ in self.rounds if end >= since), default=0.0)

    def rounds_in(self, window_s: float) -> list[tuple[int, float]]:
        """``(frames, seconds of the stages)`` of the rounds that ended within the last
        ``window_s`` (admission's round probe, ``Headroom.marginal_ratio``)."""
        since = time.monotonic() - window_s
        return [(frames, spent) for end, _, frames, spent in self.rounds if end >= since]

    def open(self, slot: Slot) -> Slot:
        """Start the task if it is not running (on the running loop); returns ``slot``."""
        loop = asyncio.get_running_loop()
        if self._task is None or self._task.done() or self._task.get_loop() is not loop:
            self._wakeup = asyncio.Event()
            self._task = loop.create_task(self._run(), name="ingest pump")
        self._open.add(slot)
        return slot

    def close(self, slot: Slot) -> None:
        """The connection ended: frames still waiting are dropped (not counted as skipped)."""
        slot.closed = True
        slot.waiting.clear()
        self._ready.pop(slot, None)
        self._open.discard(slot)
        if slot in self._steady:
            self._steady_change(slot, False)

    def offer(self, slot: Slot, seq: int, frame: Pending) -> None:
        """``frame`` (message ``seq``) is the stream's newest; a full queue drops its oldest."""
        if slot.closed:
            return
        if len(slot.waiting) >= QUEUE:
            slot.waiting.popleft()
            slot.skipped += 1
        slot.waiting.append((seq, time.monotonic(), frame))
        self._ready[slot] = None
        assert self._wakeup is not None, "FramePump.open first"
        self._wakeup.set()

    async def _run(self) -> None:
        assert self._wakeup is not None
        wakeup = self._wakeup
        loop = asyncio.get_running_loop()
        last = -math.inf
        while True:
            await wakeup.wait()
            wait = last + batch_interval(len(self._open)) - loop.time()
            if wait > 0:  # a busy server: let the other streams' frames join this batch
                await asyncio.sleep(wait)
            last = loop.time()
            wakeup.clear()
            batch = list(self._ready)
            self._ready.clear()
            now = time.monotonic()
            oldest = min((slot.waiting[0][1] for slot in batch if slot.waiting), default=now)
            taken = [(slot, seq, frame) for slot in batch for seq, frame in slot.fresh(now)]
            if taken:
                self.batches += 1
                work = self.work_s()
                try:
                    await self._process(taken)
                except Exception:  # a bug: the pump must go on for every other stream
                    log.exception("ingest pump: a batch of %d frames failed", len(taken))
                end = time.monotonic()
                self.rounds.append((end, end - oldest, len(taken), self.work_s() - work))

    async def _process(self, taken: list[tuple[Slot, int, Pending]]) -> None:
        stage = self.stage_s
        started = time.perf_counter()
        rig_at = [i for i, (slot, _, frame) in enumerate(taken)
                  if slot.fit is None and isinstance(frame, LandmarkInput)]
        rigged = dict(zip(rig_at, _rig([taken[i][2] for i in rig_at]), strict=True))  # type: ignore[misc]
        rig_s = time.perf_counter() - started
        stage["rig"] += rig_s
        rig_share = rig_s / len(rig_at) if rig_at else 0.0
        started = time.perf_counter()
        for wave in _waves(taken):  # each stream's 1st frame, then its 2nd, ...: in order per stream
            ready: list[tuple[int, RotationFrame, float]] = []  # (index in taken, frame, seconds so far)
            for i in wave:
                slot, seq, frame = taken[i]
                if slot.closed:
                    continue
                t0 = time.perf_counter()
                try:
                    if isinstance(frame, LandmarkInput):
                        done = slot.fit(frame) if slot.fit is not None else rigged[i]
                        if isinstance(done, str):
                            raise FrameError(done)
                        frame = done
                except FrameError as exc:
                    slot.reject(seq, str(exc))
                    continue
                except Exception:  # a bug, not the client's fault: say so, log it, keep the stream
                    log.exception("ingest %s: frame %d could not be processed", slot.stream.id, seq)
                    slot.reject(seq, "server error while processing this frame")
                    continue
                ready.append((i, frame, time.perf_counter() - t0))
                if slot.fit is not None:
                    stage["fit"] += ready[-1][2]
            angles, share = _extract([(taken[i][0].stream, frame) for i, frame, _ in ready])
            stage["extract"] += share * sum(pair is not None for pair in angles)
            for (i, frame, spent), pair in zip(ready, angles, strict=True):
                slot, seq, _ = taken[i]
                if slot.closed:
                    continue
                t0 = time.perf_counter()
                try:
                    slot.stream.process(frame, pair)
                except Exception:  # a bug, not the client's fault: say so, log it, keep the stream
                    log.exception("ingest %s: frame %d could not be processed", slot.stream.id, seq)
                    slot.reject(seq, "server error while processing this frame")
                    continue
                self.frames += 1
                done_s = time.perf_counter() - t0
                stage["publish"] += done_s
                frame_s = spent + (share if pair is not None else 0.0) + done_s
                slot.processed(frame_s)
                slot.frames += 1
                if slot.frames > WARM_FRAMES:
                    self._steady_work_s += frame_s + (rig_share if i in rigged else 0.0)
                elif slot.frames == WARM_FRAMES and not slot.closed:
                    self._steady_change(slot, True)
                if time.perf_counter() - started > YIELD_S:
                    await asyncio.sleep(0)
                    started = time.perf_counter()


def batch_interval(streams: int) -> float:
    """The least time (seconds) between the starts of two rounds with ``streams`` open: each
    round costs a fixed part (the rig's and the extraction's calls, about 0.5 ms on an idle core,
    twice that on the shared bench machine), so a busy server gathers more frames per round
    (about 90 at 100 streams of 30 Hz) for an added latency of at most this (``BATCH_S`` ..
    ``BATCH_MAX_S``)."""
    return min(BATCH_MAX_S, max(BATCH_S, streams * BATCH_PER_STREAM_S))


def _waves(taken: list[tuple[Slot, int, Pending]]) -> list[list[int]]:
    """Indices of ``taken`` in rounds: every stream's first frame, then every second one, ...
    (a stream's frames are extracted in order, each round's streams at once)."""
    waves: list[list[int]] = []
    count: dict[Slot, int] = {}
    for i, (slot, _, _) in enumerate(taken):
        k = count.get(slot, 0)
        count[slot] = k + 1
        if k == len(waves):
            waves.append([])
        waves[k].append(i)
    return waves


def _extract(frames: list[tuple[LiveStream, RotationFrame]]
             ) -> tuple[list[tuple[AngleFrame, AngleFrame] | None], float]:
    """The (raw, filtered) angles of each stream's frame, for all in one ``update_many`` where
    the stream's extractors are built for the frame's layout (None: ``LiveStream.process``
    extracts it, rebuilding first; so for all when there is only one), and the seconds this
    took per frame."""
    at = [j for j, (stream, frame) in enumerate(frames) if _built(stream, frame)]
    out: list[tuple[AngleFrame, AngleFrame] | None] = [None] * len(frames)
    if len(at) < 2:  # one stream: its own extractors cost less than the stacked step's fixed part
        return out, 0.0
    t0 = time.perf_counter()
    groups: list[list[AngleExtractor]] = []
    for j in at:
        ex = frames[j][0].extractor
        assert ex.raw is not None and ex.filtered is not None
        groups.append([ex.raw, ex.filtered])
    batch = [frames[j][1] for j in at]
    try:
        got = update_many(groups, [f.R for f in batch], [f.t for f in batch], [f.root for f in batch])
    except Exception:  # a bug: each stream extracts its own frame instead
        log.exception("ingest pump: the extraction of %d frames at once failed", len(at))
        return out, 0.0
    for j, (raw, filtered) in zip(at, got, strict=True):
        out[j] = (raw, filtered)
    return out, (time.perf_counter() - t0) / len(at)


def _built(stream: LiveStream, frame: RotationFrame) -> bool:
    """Whether ``stream``'s extractors are built for ``frame``'s layout (else ``process`` rebuilds)."""
    ex = stream.extractor
    return (stream.hello is not None and ex.raw is not None and ex.filtered is not None
            and (frame.info is ex.info or not ex.changed(frame.info)))


def _rig(inputs: list[LandmarkInput]) -> list[RotationFrame | str]:
    """The rig frames of ``inputs`` (their rotations in one call), in order; for a frame whose
    landmarks leave a segment undefined, the reason it is refused."""
    if not inputs:
        return []
    R = rig_rotations(np.array([x.world for x in inputs]))  # [n, 12, 3, 3]
    ok: NDArray[np.bool_] = np.asarray(np.isfinite(R).all(axis=(2, 3)))  # [n, 12]
    whole = cast(list[bool], ok.all(axis=1).tolist())
    seen = [j for j, x in enumerate(inputs) if x.visibility is not None]
    confidence: list[Float | None] = [None] * len(inputs)
    if len(seen) == len(inputs):  # the segments' confidence of every frame in one call too
        confidence = list(rig_confidence(np.array([x.visibility for x in inputs])))
    elif seen:
        for j, c in zip(seen, rig_confidence(np.array([inputs[j].visibility for j in seen])), strict=True):
            confidence[j] = c
    out: list[RotationFrame | str] = []
    rotations = list(R)  # the frames' views of R at once
    for j, x in enumerate(inputs):  # ``x.frame(R[j], confidence[j])``, made here: once per frame
        if whole[j]:
            out.append(RotationFrame(info=x.info, t=x.t, R=rotations[j], root=None, keypoints=x.keypoints,
                                     confidence=confidence[j]))
        else:
            out.append(degenerate_reason(np.flatnonzero(~ok[j])))
    return out
