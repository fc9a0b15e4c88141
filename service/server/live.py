"""A live stream: ring buffer -> extractor -> encoded frames for the broadcaster and recorders.

``LiveStream.pump`` is one asyncio task per stream. It polls the ring (a read costs a few
microseconds and never blocks), runs the stateful extractor on each new rotation frame, encodes
the angle frame once per wire format and hands it to the stream's ``Broadcaster`` and to any
frame listeners (session recorders). The extractor is rebuilt, and a new ``hello`` announced,
whenever the stream's layout changes (another estimator or table).

The hello made at a stream's first frame cannot know its rate or filter yet (null,
"sampling rate not known yet"). Once the rate is known (3 frames) the hello is made again and
re-announced, with the same layout, whenever it no longer says what the filter does (its first
design, a redesign for another rate: ``core.filters``), so viewers already connected get the new
one and late ones are greeted with it (docs/protocol.md "hello"). Such a refresh keeps the
repetition count and the keypoint layout.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from core.analysis.repetitions import RepetitionCounter, RepetitionSpec, flexion_channels
from core.extractor import AngleExtractor, AngleFrame
from core.filters import FilterInfo, FilterSpec
from core.tables import Table, load_table
from service.frames import Float, RotationFrame, StreamInfo
from service.server.broadcast import Broadcaster
from service.server.protocol import EncodedFrame, encode_frame, hello_message
from service.shm.ring_buffer import RingReader

__all__ = ["FrameListener", "FrameOutlet", "LiveFrame", "LiveStream", "StreamExtractor"]


@dataclass(frozen=True, slots=True)
class LiveFrame:
    """What listeners get per frame: the estimator's frame, raw and filtered angles, its seq.

    ``filtered`` is what the clients get: values outside their joint limits blanked (NaN) and
    listed in ``implausible``. ``raw`` (unfiltered) keeps such values and only lists them, so
    that a recorder stores them and the session's summary and exports can count what they
    blank (they apply the same rule when they read, ``core.extractor.blank_implausible``).
    """

    seq: int
    rotation: RotationFrame
    raw: AngleFrame
    filtered: AngleFrame


FrameListener = Callable[[LiveFrame], None]


class FrameOutlet(Protocol):
    """Where a stream's encoded frames and hellos also go, besides its own viewers (the bus that
    publishes them to other replicas, service/server/bus/). Called on the loop; never waits."""

    def frame(self, encoded: EncodedFrame) -> None: ...

    def hello(self, hello: str) -> None: ...


class StreamExtractor:
    """Raw and filtered ``AngleExtractor``s that follow a stream's ``StreamInfo``.

    ``table`` overrides the stream's own table (by id or path).
    """

    def __init__(self, *, filter: FilterSpec | None = None, table: str | None = None) -> None:
        self.filter = filter or FilterSpec()
        self.table_override = table
        self.info: StreamInfo | None = None
        self.table: Table | None = None
        self.filtered: AngleExtractor | None = None
        self.raw: AngleExtractor | None = None

    def changed(self, info: StreamInfo) -> bool:
        return info != self.info

    def rebuild(self, info: StreamInfo) -> None:
        table = load_table(self.table_override or info.table)
        kw = {"segments": info.segments, "rest": info.rest, "up": info.up}
        self.filtered = AngleExtractor(table, filter=self.filter, **kw)  # type: ignore[arg-type]
        self.raw = AngleExtractor(table, filter=FilterSpec(kind="none"), blank=False,  # see LiveFrame
                                  **kw)  # type: ignore[arg-type]
        self.table, self.info = table, info

    def update(self, frame: RotationFrame) -> tuple[AngleFrame, AngleFrame]:
        """(raw, filtered) angles of ``frame``; rebuilds first when its stream changed."""
        if self.changed(frame.info) or self.filtered is None or self.raw is None:
            self.rebuild(frame.info)
        assert self.filtered is not None and self.raw is not None
        raw = self.raw.update(frame.R, frame.t, frame.root)
        return raw, self.filtered.update(frame.R, frame.t, frame.root)


def _flexion(angles: Float, indices: tuple[int, ...]) -> float:
    """``float(flexion_signal(angles, indices))`` for one frame's ``angles [K]`` (the same mean,
    the same arithmetic), without its array steps: once per frame of every stream."""
    values = (angles if type(angles) is np.ndarray else np.asarray(angles, dtype=np.float64)).tolist()
    kept = [v for v in (values[i] for i in indices) if math.isfinite(v)]
    return math.fsum(kept) / len(kept) if kept else math.nan


class LiveStream:
    """One stream (``id``) read from a ring by ``reader`` (see module docstring), or fed frame by
    frame through ``process`` (ingest connections: ``reader`` None, no pump task).

    ``monotonic_clock``: the stream's capture times are this machine's ``time.monotonic()`` (a
    camera, a pushed browser frame), so the capture-to-send age can be measured; False for
    media or replay times. ``keypoints``: pass the estimator's image keypoints on to the
    clients (the opt-in preview: ``keypoints`` in the hello, ``kp`` in each frame) when the
    stream's info names any.
    """

    def __init__(self, stream_id: str, reader: RingReader | None, *, extractor: StreamExtractor | None = None,
                 broadcaster: Broadcaster | None = None, poll_s: float = 0.004,
                 monotonic_clock: bool = False, keypoints: bool = False) -> None:
        self.id = stream_id
        self.reader = reader
        self.extractor = extractor or StreamExtractor()
        self.broadcaster = broadcaster or Broadcaster()
        self.poll_s = poll_s
        self.monotonic_clock = monotonic_clock
        self.keypoints = keypoints
        self._kp_count: int | None = None  # keypoints per frame, while they are sent
        self.listeners: list[FrameListener] = []
        self.outlets: list[FrameOutlet] = []
        self.hello: str | None = None
        self._hello_filter: FilterInfo | None = None  # the filter as ``hello`` states it
        self._hello_rate: float | None = None  # the nominal rate ``hello`` states
        self.seq = 0
        self.reps = RepetitionCounter(RepetitionSpec(direction="auto"))
        self._rep_channels: tuple[int, ...] = ()
        self.frames_in = 0
        self.missed = 0
        self.process_s: deque[float] = deque(maxlen=600)  # extraction + encoding per frame
        self._rate: deque[float] = deque(maxlen=61)

    @property
    def nominal_rate_hz(self) -> float | None:
        if len(self._rate) < 3:
            return None
        dt = float(np.median(np.diff(np.asarray(self._rate))))
        return 1.0 / dt if dt > 0 else None

    def step(self) -> int:
        """Process every frame that arrived in the ring since the last call; returns how many."""
        if self.reader is None:
            return 0
        frames, missed = self.reader.read_new()
        self.missed += missed
        for frame in frames:
            self.process(frame)
        return len(frames)

    def process(self, frame: RotationFrame, angles: tuple[AngleFrame, AngleFrame] | None = None) -> LiveFrame:
        """Extract, encode once, publish and hand to listeners one rotation frame. ``angles``: its
        (raw, filtered) angles when the caller stepped this stream's extractors itself (the ingest
        pump, for many streams at once); ignored when the stream's layout changes with it."""
        start = time.perf_counter()
        ex = self.extractor
        if (frame.info is not ex.info and ex.changed(frame.info)) or self.hello is None:
            ex.rebuild(frame.info)
            self._announce(frame.info)
            angles = None
        raw, filtered = ex.update(frame) if angles is None else angles
        t = frame.t
        self._rate.append(t)
        # the hello's check, its common case inline: the rate known, the filter's info the same object
        if (self._hello_rate is None or ex.filtered is None
                or ex.filtered.filter_info() is not self._hello_filter) and self._hello_outdated():
            self._send_hello(frame.info, relayout=False)
        chans = self._rep_channels
        if chans and filtered.valid:
            self.reps.update(t, _flexion(filtered.angles, chans))
        age = (time.monotonic() - t) * 1e3 if self.monotonic_clock else None
        kp = frame.keypoints
        if kp is not None and kp.shape != (self._kp_count, 3):
            kp = None  # not the layout the hello announced
        broadcaster = self.broadcaster
        encoded = encode_frame(filtered, seq=self.seq, sent_ms=time.time_ns() // 1_000_000, age_ms=age,
                               reps=self.reps.count, json_too=broadcaster.wants_json,
                               with_keypoints=self._kp_count is not None, keypoints=kp)
        broadcaster.publish(encoded)
        for outlet in self.outlets:
            outlet.frame(encoded)
        live = LiveFrame(seq=self.seq, rotation=frame, raw=raw, filtered=filtered)
        if self.listeners:
            for listener in list(self.listeners):
                listener(live)
        self.seq += 1
        self.frames_in += 1
        self.process_s.append(time.perf_counter() - start)
        return live

    def _announce(self, info: StreamInfo) -> None:
        """A new layout: repetition channels and keypoints set up afresh, then its hello."""
        ex = self.extractor
        assert ex.filtered is not None
        self._rep_channels = flexion_channels([c.name for c in ex.filtered.channels])
        self.reps.reset()
        self._kp_count = len(info.keypoint_names) if self.keypoints and info.keypoint_names else None
        self._send_hello(info, relayout=True)

    def _hello_outdated(self) -> bool:
        """Whether the hello should be made again (module docstring): the rate is known and the
        hello states none, or the filter's design is no longer the one it states. Cheap while
        nothing changed: one ``filter_info`` and a comparison per frame."""
        ex = self.extractor
        assert ex.filtered is not None
        if self._hello_rate is not None:
            now = ex.filtered.filter_info()
            if now is self._hello_filter or now == self._hello_filter:
                return False
        return self.nominal_rate_hz is not None

    def _send_hello(self, info: StreamInfo, *, relayout: bool) -> None:
        """Make the hello for the current layout, filter and rate; greet every viewer with it (their
        queued frames are kept unless ``relayout``: a new layout) and pass it to the outlets (other
        replicas). Late viewers get ``self.hello``."""
        ex = self.extractor
        assert ex.table is not None and ex.filtered is not None
        self._hello_filter = ex.filtered.filter_info()
        self._hello_rate = self.nominal_rate_hz
        self.hello = hello_message(stream_id=self.id, info=info, table=ex.table,
                                   channels=ex.filtered.channels, filter=self._hello_filter,
                                   nominal_rate_hz=self._hello_rate, keypoints=self.keypoints)
        self.broadcaster.announce(self.hello, keep_queue=not relayout)
        for outlet in self.outlets:
            outlet.hello(self.hello)

    async def pump(self) -> None:
        """Process the ring's new frames forever (cancel the task to stop), yielding to the event
        loop between frames so that a backlog never starves the clients' senders."""
        assert self.reader is not None, "a fed stream (no ring) has no pump"
        while True:
            frames, missed = self.reader.read_new()
            self.missed += missed
            for frame in frames:
                self.process(frame)
                await asyncio.sleep(0)
            await asyncio.sleep(self.poll_s)
