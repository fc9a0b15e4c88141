"""A single-producer ring of ``RotationFrame`` slots in POSIX shared memory.

Roles. The *owner* (the service or a supervisor) creates the ring with a fixed layout,
``RotationRing.create(instance)``, and unlinks it when it closes. One *writer* (the worker
process) and any number of *readers* attach to it by name (``RingWriter.attach(name)``,
``RingReader.attach(name)``); attaching or closing never removes the segment, and a second
writer is refused while the first one's process is alive. The writer never
blocks and never waits for readers: frame ``seq`` goes to slot ``seq % slots`` and overwrites
the oldest one. Readers poll: ``latest()`` gives the newest complete frame, ``read_new()``
every frame written since its previous call plus how many it lost to overwriting. Returned
arrays are float64 copies; nothing returned aliases shared memory. A handle is for one thread.

    ring = RotationRing.create("cam0")            # owner; ring.close() unlinks
    writer = RingWriter.attach(ring.name)         # in the worker process
    writer.set_stream(estimator.info)             # optional: write() publishes frame.info
    writer.write(frame)                           # -> sequence number 0, 1, ...
    reader = RingReader.attach(ring.name)         # anywhere
    frames, missed = reader.read_new()            # or reader.latest()

Streams. ``RotationFrame.info`` is not copied per frame: the writer publishes the
``StreamInfo`` as JSON in the header under a new *generation* (``set_stream``, or implicitly on
the first ``write`` of a frame whose ``info`` is another object with other content). Each slot
records the generation it was written under; readers parse each generation once and skip
frames of an older generation than the header's, so after ``set_stream`` returns, no reader
returns a frame of the previous stream. ``RotationFrame.extra`` is not carried.

Names. ``ring_name(instance)`` = ``jointangles-<instance>-rotations``, with ``instance`` 1 to
32 characters of ``[a-z0-9-]``, starting and ending with a letter or digit. A segment
survives a crash in ``/dev/shm``; ``create`` removes a stale one of the same name, unless the
owner recorded in it is still alive (``FileExistsError``).

Resource tracker (cpython gh-82300). The ring maps its segment with ``shm_open`` + ``mmap``
itself (``service.shm.segments.Shm``, shared with the preview slot) rather than through
``multiprocessing.shared_memory.SharedMemory``, so no process ever registers it with
``multiprocessing``'s resource tracker (``Shm`` says why unregistering after attaching is not
enough on 3.11): a worker exiting or being killed never unlinks the
owner's segment or warns about leaked objects. The owner unlinks it itself on ``close()``,
on ``__exit__`` and at interpreter exit (``atexit``; a SIGTERM handler must exit through
``sys.exit`` for that to run); a handle dropped without ``close()`` unmaps when collected.

Memory layout (native little-endian; "word" = int64; all offsets in bytes):

- header, 256 bytes: words 0 magic ``b"JANGRING"``, 1 layout version, 2 slots,
  3 max_segments, 4 max_keypoints, 5 slot size, 6 metadata capacity, 7 owner pid,
  8 writer pid (0: none), 9 write count (= next sequence number), 10 metadata lock,
  11 generation (0: no stream yet), 12 metadata length, 13 metadata CRC-32.
- metadata, 64 KiB at 256: the stream's ``StreamInfo`` as UTF-8 JSON (``rest`` as nested
  lists, exact float64 round trip).
- slots at 65792, each ``160 + 4 * (3 + 10 * max_segments + 3 * max_keypoints)`` bytes
  rounded up to 64: words 0 lock, 1 CRC-32 of bytes 16 up to the end of the used floats,
  2 sequence number, 3 generation, 4 source frame index, 5 capture time (float64), 6 J,
  7 K, 8 flags (1 valid, 2 has root, 4 has keypoints, 8 has confidence), 9 reason length;
  bytes 96-159 the reason (UTF-8, truncated to 64 bytes on a character boundary); from byte
  160 float32 values packed for this frame's J and K: root ``[3]``, R ``[J, 3, 3]``,
  confidence ``[J]``, keypoints ``[K, 3]``.

Consistency. Each slot, and the metadata, is guarded by a sequence lock: the writer makes the
lock odd, writes, stores the CRC, makes it even again, then advances the write count; a reader
copies the slot and discards the copy if the lock was odd or changed meanwhile (the frame
was being overwritten, so it counts as missed). This relies on stores becoming visible in
program order, which x86-64 guarantees (TSO): supported platform is Linux on x86-64. On
weakly ordered CPUs (ARM) the seqlock alone does not exclude a torn copy; the CRC-32 over
each slot (and the metadata) makes a reader reject one there too, but that path is untested.
"""

from __future__ import annotations

import atexit
import enum
import json
import os
import re
import time
import zlib
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Self

import numpy as np
from numpy.typing import NDArray

from service.frames import RotationFrame, StreamInfo
from service.shm.segments import (
    HandleState,
    Shm,
    pid_alive,
    remove_stale_segment,
    segment_name,
    shm_unlink,
)

__all__ = [
    "REASON_BYTES",
    "RingReader",
    "RingState",
    "RingWriter",
    "RotationRing",
    "remove_stale_ring",
    "ring_name",
]

#: Longest reason kept per frame, in UTF-8 bytes.
REASON_BYTES = 64

_MAGIC = int.from_bytes(b"JANGRING", "little", signed=True)
_VERSION = 1
_HEADER_BYTES = 256
_META_OFFSET = _HEADER_BYTES
_META_CAPACITY = 64 * 1024
_SLOTS_OFFSET = _META_OFFSET + _META_CAPACITY
_SLOT_HEADER_BYTES = 160
_REASON_OFFSET = 96
_F0 = _SLOT_HEADER_BYTES // 4  # first float32 of a slot
_CRC_FROM = 16

# header words
_H_MAGIC, _H_VERSION, _H_SLOTS, _H_MAX_SEG, _H_MAX_KP, _H_SLOT_SIZE, _H_META_CAP = range(7)
_H_OWNER, _H_WRITER, _H_COUNT, _H_META_LOCK, _H_GEN, _H_META_LEN, _H_META_CRC = range(7, 14)
# slot words
_S_LOCK, _S_CRC, _S_SEQ, _S_GEN, _S_INDEX, _S_TIME, _S_J, _S_K, _S_FLAGS, _S_REASON = range(10)
_VALID, _HAS_ROOT, _HAS_KEYPOINTS, _HAS_CONFIDENCE = 1, 2, 4, 8

_NAME = re.compile(r"jointangles-([a-z0-9-]+)-rotations")
_RETRIES = 8  # re-reads of a slot whose CRC did not match (weakly ordered CPUs only), or by latest()
_META_WAIT_S = 0.005  # longest spin while set_stream writes the metadata (tens of microseconds)

Float32 = NDArray[np.float32]
_SlotViews = tuple[Float32, Float32, Float32, Float32, memoryview]  # root, R, confidence, keypoints, CRC
_OWNED: set[str] = set()  # rings this process created and has not closed


RingState = HandleState  # the ring's handles: OPEN until close()


def ring_name(instance: str) -> str:
    """The shared-memory name of an instance's ring, ``jointangles-<instance>-rotations``."""
    return segment_name(instance, "rotations")


@dataclass(frozen=True, slots=True)
class _Layout:
    slots: int
    max_segments: int
    max_keypoints: int

    @property
    def floats(self) -> int:
        return 3 + 10 * self.max_segments + 3 * self.max_keypoints

    @property
    def slot_size(self) -> int:
        return -(-(_SLOT_HEADER_BYTES + 4 * self.floats) // 64) * 64

    @property
    def total(self) -> int:
        return _SLOTS_OFFSET + self.slots * self.slot_size


def _check_count(name: str, value: int, low: int, high: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise ValueError(f"{name}: expected an integer in [{low}, {high}], got {value!r}")


class _Segment:
    """One process's mapping of a ring and the views made into it."""

    def __init__(self, shm: Shm, layout: _Layout) -> None:
        self.shm = shm
        self.layout = layout
        self.buf = shm.buf
        self.q: memoryview = self.buf[:layout.total].cast("q")
        self.d: Any = self.buf[:layout.total].cast("d")  # typeshed: memoryview stores int only
        size = layout.slot_size
        self.slot_base = [(_SLOTS_OFFSET + i * size) // 8 for i in range(layout.slots)]
        self.slot_mv = [self.buf[_SLOTS_OFFSET + i * size:_SLOTS_OFFSET + (i + 1) * size]
                        for i in range(layout.slots)]
        self.floats: Float32 = np.frombuffer(self.buf, np.float32, count=layout.slots * size // 4,
                                             offset=_SLOTS_OFFSET).reshape(layout.slots, size // 4)
        self.views: dict[int, list[_SlotViews]] = {}  # the writer's, per keypoint count
        self.closed = False

    @classmethod
    def attach(cls, name: str) -> _Segment:
        match = _NAME.fullmatch(name) if isinstance(name, str) else None
        if match is None:
            raise ValueError(f"name: expected a ring name jointangles-<instance>-rotations "
                             f"(see ring_name), got {name!r}")
        ring_name(match.group(1))  # same rules as for create
        try:
            shm = Shm(name)
        except FileNotFoundError:
            raise FileNotFoundError(f"no rotation ring named {name!r} (/dev/shm/{name}): "
                                    f"is its owner running?") from None
        try:
            layout = cls._read_layout(shm)
        except BaseException:
            shm.close()
            raise
        return cls(shm, layout)

    @staticmethod
    def _read_layout(shm: Shm) -> _Layout:
        if shm.size < _HEADER_BYTES:
            raise ValueError(f"shared memory {shm.name!r}: {shm.size} bytes, too small for a "
                             f"rotation ring header ({_HEADER_BYTES} bytes)")
        head = shm.buf[:_HEADER_BYTES].cast("q")
        try:
            magic, version = head[_H_MAGIC], head[_H_VERSION]
            found = (head[_H_SLOTS], head[_H_MAX_SEG], head[_H_MAX_KP])
            slot_size, meta_cap = head[_H_SLOT_SIZE], head[_H_META_CAP]
        finally:
            head.release()
        if magic != _MAGIC:
            raise ValueError(f"shared memory {shm.name!r} is not a jointangles rotation ring: "
                             f"magic {magic.to_bytes(8, 'little', signed=True)!r}, "
                             f"expected {_MAGIC.to_bytes(8, 'little', signed=True)!r}")
        if version != _VERSION:
            raise ValueError(f"rotation ring {shm.name!r} has layout version {version}, this code "
                             f"reads version {_VERSION}: restart its owner with the same version")
        layout = _Layout(*found)
        if slot_size != layout.slot_size or meta_cap != _META_CAPACITY or shm.size < layout.total:
            raise ValueError(f"rotation ring {shm.name!r}: inconsistent header (slot size "
                             f"{slot_size}, metadata {meta_cap}, {shm.size} bytes) for {layout}")
        return layout

    def close(self) -> None:
        """Release every view, then the mapping (a view left alive would make this fail)."""
        if self.closed:
            return
        self.closed = True
        self.views.clear()
        del self.floats
        for mv in self.slot_mv:
            mv.release()
        self.slot_mv = []
        self.q.release()
        self.d.release()
        self.shm.close()

    def __del__(self) -> None:  # a handle dropped without close(): unmap quietly
        try:  # noqa: SIM105 (no module lookups: this may run at interpreter shutdown)
            self.close()
        except Exception:
            pass


class _Handle:
    """What owner, writer and reader share: a mapping, a state and the context protocol."""

    _seg: _Segment
    _state: RingState
    _name: str

    @property
    def name(self) -> str:
        """The shared-memory name (``ring_name(instance)``)."""
        return self._name

    @property
    def state(self) -> RingState:
        return self._state

    @property
    def slots(self) -> int:
        return self._seg.layout.slots

    @property
    def max_segments(self) -> int:
        return self._seg.layout.max_segments

    @property
    def max_keypoints(self) -> int:
        return self._seg.layout.max_keypoints

    @property
    def write_count(self) -> int:
        """Frames written to the ring so far, by all writers (= the next sequence number)."""
        self._check_open()
        count: int = self._seg.q[_H_COUNT]
        return count

    def _check_open(self) -> None:
        if self._state is not RingState.OPEN:
            raise RuntimeError(f"{type(self).__name__} {self._name!r}: expected state open, "
                               f"got {self._state.value} (attach again to use the ring)")

    def close(self) -> None:
        """Unmap the ring in this process (idempotent)."""
        if self._state is RingState.OPEN:
            self._state = RingState.CLOSED
            self._seg.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self._name!r}, state={self._state.value})"


class RotationRing(_Handle):
    """The owner's handle: creates the segment, and unlinks it on ``close()`` or at exit."""

    def __init__(self, seg: _Segment, name: str) -> None:
        self._seg, self._name, self._state = seg, name, RingState.OPEN
        self._pid = os.getpid()
        _OWNED.add(name)
        atexit.register(self.close)

    @classmethod
    def create(cls, instance: str, *, slots: int = 64, max_segments: int = 128,
               max_keypoints: int = 128) -> RotationRing:
        """Create the ring ``ring_name(instance)``, replacing a stale one left by a crash.

        Raises ``ValueError`` for a bad instance or layout, ``FileExistsError`` when a ring of
        that name belongs to another owner that is still running.
        """
        name = ring_name(instance)
        if name in _OWNED:
            raise FileExistsError(f"rotation ring {name!r} is already open in this process")
        _check_count("slots", slots, 2, 1 << 16)
        _check_count("max_segments", max_segments, 1, 4096)
        _check_count("max_keypoints", max_keypoints, 0, 4096)
        layout = _Layout(slots, max_segments, max_keypoints)
        try:
            shm = Shm(name, create=True, size=layout.total)
        except FileExistsError:
            remove_stale_ring(name)
            shm = Shm(name, create=True, size=layout.total)
        head = shm.buf[:_HEADER_BYTES].cast("q")
        values = {_H_VERSION: _VERSION, _H_SLOTS: slots, _H_MAX_SEG: max_segments,
                  _H_MAX_KP: max_keypoints, _H_SLOT_SIZE: layout.slot_size,
                  _H_META_CAP: _META_CAPACITY, _H_OWNER: os.getpid()}
        for word, value in values.items():
            head[word] = value
        head[_H_MAGIC] = _MAGIC  # last: a ring with a magic number is complete
        head.release()
        return cls(_Segment(shm, layout), name)

    def close(self) -> None:
        """Unlink the segment and unmap it (idempotent). Attached writers and readers keep
        their mapping until they close; nothing new can attach. A forked child never unlinks
        its parent's ring."""
        if self._state is RingState.OPEN:
            atexit.unregister(self.close)
            if os.getpid() == self._pid:
                shm_unlink(self._name)
                _OWNED.discard(self._name)
        super().close()


def remove_stale_ring(name: str) -> None:
    """Unlink the ring ``name`` when its recorded owner is gone (FileExistsError when alive)."""
    remove_stale_segment(name, what="rotation ring", magic=_MAGIC, header_bytes=_HEADER_BYTES,
                         magic_word=_H_MAGIC, owner_word=_H_OWNER)


class RingWriter(_Handle):
    """The one producer of a ring: ``set_stream(info)`` (optional), then ``write(frame)``."""

    def __init__(self, seg: _Segment, name: str) -> None:
        self._seg, self._name, self._state = seg, name, RingState.OPEN
        q = seg.q
        self._seq: int = q[_H_COUNT]
        self._info: StreamInfo | None = None
        self._meta = b""
        self._gen = 0
        self._j = 0
        self._views = seg.views
        self._repair()
        q[_H_WRITER] = os.getpid()

    @classmethod
    def attach(cls, name: str) -> RingWriter:
        """Attach as the ring's writer; ``RuntimeError`` if another live process is one."""
        seg = _Segment.attach(name)
        writer: int = seg.q[_H_WRITER]
        if writer != os.getpid() and pid_alive(writer):
            seg.close()
            raise RuntimeError(f"rotation ring {name!r} already has a writer (pid {writer}); "
                               f"a ring has a single producer")
        return cls(seg, name)

    def _repair(self) -> None:
        """Even out the locks a killed writer left odd (its torn slot is never read: the write
        count was not advanced past it)."""
        q, seg = self._seg.q, self._seg
        for base in seg.slot_base:
            if q[base + _S_LOCK] & 1:
                q[base + _S_SEQ] = -1
                q[base + _S_LOCK] += 1
        if q[_H_META_LOCK] & 1:  # torn metadata: publish "no stream" under a new generation
            q[_H_META_LEN] = 0
            q[_H_META_CRC] = zlib.crc32(b"")
            q[_H_GEN] += 1
            q[_H_META_LOCK] += 1

    def close(self) -> None:
        """Detach (idempotent); the ring and its frames stay for the readers."""
        if self._state is RingState.OPEN and self._seg.q[_H_WRITER] == os.getpid():
            self._seg.q[_H_WRITER] = 0
        super().close()

    def set_stream(self, info: StreamInfo) -> int:
        """Publish ``info`` as a new stream and return its generation (1, 2, ...).

        Frames written before are from then on skipped by readers. Refuses (``ValueError``)
        more segments or keypoint names than the ring holds.
        """
        self._check_open()
        layout = self._seg.layout
        if len(info.segments) > layout.max_segments:
            raise ValueError(f"StreamInfo.segments: {len(info.segments)} segments, the ring "
                             f"holds at most max_segments={layout.max_segments}")
        if len(info.keypoint_names) > layout.max_keypoints:
            raise ValueError(f"StreamInfo.keypoint_names: {len(info.keypoint_names)} names, the "
                             f"ring holds at most max_keypoints={layout.max_keypoints}")
        data = _encode_info(info)
        if len(data) > _META_CAPACITY:
            raise ValueError(f"StreamInfo: {len(data)} bytes of JSON, the ring's metadata holds "
                             f"at most {_META_CAPACITY}")
        q, buf = self._seg.q, self._seg.buf
        lock = q[_H_META_LOCK]
        q[_H_META_LOCK] = lock + 1
        buf[_META_OFFSET:_META_OFFSET + len(data)] = data
        q[_H_META_LEN] = len(data)
        q[_H_META_CRC] = zlib.crc32(data)
        gen: int = q[_H_GEN] + 1
        q[_H_GEN] = gen
        q[_H_META_LOCK] = lock + 2
        self._info, self._meta, self._gen, self._j = info, data, gen, len(info.segments)
        self._views.clear()
        return gen

    def write(self, frame: RotationFrame) -> int:
        """Copy ``frame`` into the next slot and return its sequence number (0, 1, ...).

        Publishes ``frame.info`` first when it is another object than the last one and its
        content differs (keep one ``StreamInfo`` per stream: the comparison encodes JSON).
        Shapes, with J = ``len(info.segments)``: ``R [J, 3, 3]``, ``root [3]``, ``confidence
        [J]``, ``keypoints [K, 3]`` with K at most ``max_keypoints``; else ``ValueError``.
        """
        if self._state is not RingState.OPEN:
            self._check_open()
        info = frame.info
        if info is not self._info:
            self._adopt(info)
        j = self._j
        R, root, kp, conf = frame.R, frame.root, frame.keypoints, frame.confidence
        if R.shape != (j, 3, 3):
            raise ValueError(f"RotationFrame.R: expected shape ({j}, 3, 3) for the stream's {j} "
                             f"segments, got {R.shape}")
        flags = _VALID if frame.valid else 0
        if root is not None:
            if root.shape != (3,):
                raise ValueError(f"RotationFrame.root: expected shape (3,), got {root.shape}")
            flags |= _HAS_ROOT
        if conf is not None:
            if conf.shape != (j,):
                raise ValueError(f"RotationFrame.confidence: expected shape ({j},), got {conf.shape}")
            flags |= _HAS_CONFIDENCE
        k = 0
        if kp is not None:
            if kp.ndim != 2 or kp.shape[1] != 3:
                raise ValueError(f"RotationFrame.keypoints: expected shape [K, 3], got {kp.shape}")
            k = kp.shape[0]
            if k > self._seg.layout.max_keypoints:
                raise ValueError(f"RotationFrame.keypoints: {k} keypoints, the ring holds at most "
                                 f"max_keypoints={self._seg.layout.max_keypoints}")
            flags |= _HAS_KEYPOINTS
        views = self._views.get(k)
        if views is None:
            views = self._views[k] = self._make_views(j, k)
        seq = self._seq
        slot = seq % len(views)
        v_root, v_R, v_conf, v_kp, crc_mv = views[slot]
        q = self._seg.q
        base = self._seg.slot_base[slot]
        lock = q[base]
        q[base] = lock + 1  # odd: writing
        q[base + _S_SEQ] = seq
        q[base + _S_GEN] = self._gen
        q[base + _S_INDEX] = frame.index
        self._seg.d[base + _S_TIME] = frame.t
        q[base + _S_J] = j
        q[base + _S_K] = k
        q[base + _S_FLAGS] = flags
        reason = frame.reason
        if reason:
            data = reason.encode("utf-8")
            if len(data) > REASON_BYTES:
                data = data[:REASON_BYTES].decode("utf-8", "ignore").encode("utf-8")
            off = base * 8 + _REASON_OFFSET
            self._seg.buf[off:off + len(data)] = data
            q[base + _S_REASON] = len(data)
        else:
            q[base + _S_REASON] = 0
        v_R[...] = R
        if root is not None:
            v_root[...] = root
        if conf is not None:
            v_conf[...] = conf
        if kp is not None:
            v_kp[...] = kp
        q[base + _S_CRC] = zlib.crc32(crc_mv)
        q[base] = lock + 2  # even: done
        q[_H_COUNT] = seq + 1
        self._seq = seq + 1
        return seq

    def _adopt(self, info: StreamInfo) -> None:
        """Make ``info`` the current stream, publishing it only if its content is new."""
        if self._info is not None and _encode_info(info) == self._meta:
            self._info = info
        else:
            self.set_stream(info)

    def _make_views(self, j: int, k: int) -> list[_SlotViews]:
        """Per slot: views of root, R, confidence and keypoints for J segments and K keypoints,
        and the byte range the CRC covers."""
        if len(self._views) > 4:
            self._views.clear()
        seg, a, b, c = self._seg, _F0 + 3, _F0 + 3 + 9 * j, _F0 + 3 + 10 * j
        end = c + 3 * k
        return [(row[_F0:a], row[a:b].reshape(j, 3, 3), row[b:c], row[c:end].reshape(k, 3),
                 mv[_CRC_FROM:4 * end]) for row, mv in zip(seg.floats, seg.slot_mv, strict=True)]


class _Missed(enum.Enum):
    MISSED = 0


_MISSED = _Missed.MISSED


class RingReader(_Handle):
    """A consumer of a ring: ``latest()`` (newest frame) or ``read_new()`` (every new frame)."""

    def __init__(self, seg: _Segment, name: str) -> None:
        self._seg, self._name, self._state = seg, name, RingState.OPEN
        self._next: int = seg.q[_H_COUNT]
        self._gen = 0
        self._info: StreamInfo | None = None
        self._copy = bytearray(seg.layout.slot_size)
        self._copy_mv = memoryview(self._copy)
        self._cq = self._copy_mv.cast("q")
        self._cd = self._copy_mv.cast("d")
        self._cf = np.frombuffer(self._copy, np.float32)

    @classmethod
    def attach(cls, name: str) -> RingReader:
        """Attach to the ring ``name``; ``read_new`` then starts with the next frame written."""
        return cls(_Segment.attach(name), name)

    @property
    def stream(self) -> StreamInfo | None:
        """The current stream's info as last seen by this reader (None before any)."""
        return self._info

    def latest(self) -> RotationFrame | None:
        """The newest complete frame of the current stream, or None if there is none yet.

        Does not move the position of ``read_new``; calling it twice may give the same frame.
        """
        self._check_open()
        q = self._seg.q
        for _ in range(_RETRIES):
            count: int = q[_H_COUNT]
            if count == 0:
                return None
            if q[_H_GEN] != self._gen:
                self._sync()
            frame = self._read(count - 1)
            if frame is not _MISSED:
                return frame
        return None  # the writer lapped this reader on every try (it is starved of CPU)

    def read_new(self) -> tuple[list[RotationFrame], int]:
        """Frames written since the previous call (or since attaching), oldest first, and how
        many of those were overwritten before they could be read. Frames of a previous stream
        are skipped (not counted).

        Slots are read newest first: when the reader is behind, the writer overwrites the
        oldest ones meanwhile, and the first overwritten one means all older ones are too.
        """
        self._check_open()
        q, slots = self._seg.q, self._seg.layout.slots
        count: int = q[_H_COUNT]
        start = max(self._next, count - slots)
        if q[_H_GEN] != self._gen:
            self._sync()
        frames: list[RotationFrame] = []
        seq = count - 1
        while seq >= start:
            frame = self._read(seq)
            if frame is _MISSED:
                break
            if frame is not None:
                frames.append(frame)
            seq -= 1
        missed = seq + 1 - self._next
        self._next = count
        frames.reverse()
        return frames, missed

    def _read(self, seq: int) -> RotationFrame | _Missed | None:
        """Frame ``seq``; None if it belongs to another stream, MISSED if overwritten."""
        seg, cq = self._seg, self._cq
        q = seg.q
        slot = seq % seg.layout.slots
        base = seg.slot_base[slot]
        src = seg.slot_mv[slot]
        max_j, max_k = seg.layout.max_segments, seg.layout.max_keypoints
        for _ in range(_RETRIES):
            lock = q[base]
            if lock & 1:
                return _MISSED  # being rewritten with seq + k * slots
            self._copy_mv[:] = src
            if q[base] != lock or cq[_S_SEQ] != seq:
                return _MISSED
            j, k = cq[_S_J], cq[_S_K]
            n = 3 + 10 * j + 3 * k
            if (0 < j <= max_j and 0 <= k <= max_k
                    and zlib.crc32(self._copy_mv[_CRC_FROM:_SLOT_HEADER_BYTES + 4 * n]) == cq[_S_CRC]):
                break
        else:
            return _MISSED  # torn on every try (weakly ordered CPU and a busy writer)
        gen = cq[_S_GEN]
        if gen != self._gen:
            if gen < self._gen:
                return None
            self._sync()
            if gen != self._gen:
                return None
        info = self._info
        if info is None:
            return None
        out = self._cf[_F0:_F0 + n].astype(np.float64)
        flags = cq[_S_FLAGS]
        b, c = 3 + 9 * j, 3 + 10 * j
        reason = ""
        length = cq[_S_REASON]
        if length:
            reason = bytes(self._copy_mv[_REASON_OFFSET:_REASON_OFFSET + length]).decode("utf-8", "replace")
        return RotationFrame(
            info=info, t=self._cd[_S_TIME], R=out[3:b].reshape(j, 3, 3),
            root=out[:3] if flags & _HAS_ROOT else None,
            keypoints=out[c:].reshape(k, 3) if flags & _HAS_KEYPOINTS else None,
            confidence=out[b:c] if flags & _HAS_CONFIDENCE else None,
            valid=bool(flags & _VALID), reason=reason, index=cq[_S_INDEX])

    def _sync(self) -> None:
        """Read the header's stream info under its lock; none (generation -1) if it is torn."""
        q, buf = self._seg.q, self._seg.buf
        deadline = time.perf_counter() + _META_WAIT_S
        while time.perf_counter() < deadline:
            lock = q[_H_META_LOCK]
            if lock & 1:
                continue
            gen, length, crc = q[_H_GEN], q[_H_META_LEN], q[_H_META_CRC]
            if not 0 <= length <= _META_CAPACITY:
                continue
            data = bytes(buf[_META_OFFSET:_META_OFFSET + length])
            if q[_H_META_LOCK] != lock or zlib.crc32(data) != crc:
                continue
            if gen == self._gen:
                return
            self._gen, self._info = gen, (_decode_info(data) if length else None)
            return
        self._gen, self._info = -1, None


def _encode_info(info: StreamInfo) -> bytes:
    return json.dumps(info.to_dict(), separators=(",", ":")).encode("utf-8")


def _decode_info(data: bytes) -> StreamInfo:
    info = StreamInfo.from_dict(json.loads(data))
    if info.rest is not None:
        info.rest.flags.writeable = False  # shared by every frame of the stream
    return info
