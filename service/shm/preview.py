"""The opt-in camera preview: one JPEG image, latest wins, in POSIX shared memory.

Off unless the service runs with ``--preview``: without it no slot exists and no image leaves
the worker. With it, the worker (``PreviewPublisher``) downscales the image it has just
estimated to at most 640 x 720 px, encodes it as JPEG (quality 70) at most 15 times a second
and publishes it into the slot; the service process (``PreviewReader``) polls it and streams it
to the browser pages (``GET /api/preview.mjpg``). Images are never written to disk.

Roles, as for the rotation ring (``service.shm.ring_buffer``; both map their segments through
``service.shm.segments``: ``shm_open`` + ``mmap``, unknown to ``multiprocessing``'s resource tracker). The
*owner* (the ``WorkerSupervisor``) creates the slot, ``PreviewSlot.create(instance)``, and
unlinks it on ``close()``, ``__exit__`` or at interpreter exit; a stale slot of the same name
left by a crash is removed at creation unless its recorded owner is alive. One *writer* (the
worker process) and any number of readers attach by name; a worker that is restarted attaches
again and goes on with the next sequence number.

    slot = PreviewSlot.create("cam0")                 # owner; slot.close() unlinks
    writer = PreviewWriter.attach(slot.name)          # in the worker
    writer.publish(jpeg, t=t, width=w, height=h)      # -> 1, 2, ... (never blocks)
    reader = PreviewReader.attach(slot.name)          # in the service
    image = reader.latest(after=last_seq)             # PreviewImage or None

Names. ``preview_name(instance)`` = ``jointangles-<instance>-preview`` (``instance`` as for
``ring_name``).

Layout (native little-endian; word = int64): header 128 bytes: words 0 magic ``b"JANGPREV"``,
1 layout version, 2 capacity (bytes for the JPEG), 3 owner pid, 4 writer pid (0: none),
5 sequence lock, 6 sequence number of the image held (0: none yet), 7 its length in bytes,
8 its capture time (float64), 9 width, 10 height (px), 11 CRC-32 of the JPEG, 12 closed (1 once
the owner closed the slot). The JPEG follows at byte 128.

Consistency: the writer makes the lock odd, writes the image and its header words, makes the
lock even. A reader copies the image and discards the copy when the lock was odd or changed
meanwhile or the CRC does not match (a torn read, counted in ``PreviewReader.torn``). As for the
ring, this relies on x86-64's store order; the CRC also rejects a torn copy elsewhere.
"""

from __future__ import annotations

import atexit
import os
import time
import zlib
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Self

import cv2
import numpy as np

from service.frames import ImageFrame
from service.shm.segments import (
    HandleState,
    Shm,
    pid_alive,
    remove_stale_segment,
    segment_name,
    shm_unlink,
)

__all__ = [
    "DEFAULT_CAPACITY",
    "PreviewImage",
    "PreviewPublisher",
    "PreviewReader",
    "PreviewSlot",
    "PreviewWriter",
    "preview_name",
]

#: Bytes the slot holds for one JPEG (a 640 px image at quality 70 takes 30-80 KB).
DEFAULT_CAPACITY = 1 << 20

_MAGIC = int.from_bytes(b"JANGPREV", "little", signed=True)
_VERSION = 1
_HEADER_BYTES = 128
_H_MAGIC, _H_VERSION, _H_CAPACITY, _H_OWNER, _H_WRITER, _H_LOCK, _H_SEQ = range(7)
_H_LEN, _H_TIME, _H_WIDTH, _H_HEIGHT, _H_CRC, _H_CLOSED = range(7, 13)
_RETRIES = 4
_OWNED: set[str] = set()  # slots this process created and has not closed


SlotState = HandleState  # the slot's handles: OPEN until close()


def preview_name(instance: str) -> str:
    """The shared-memory name of an instance's preview slot, ``jointangles-<instance>-preview``."""
    return segment_name(instance, "preview")


@dataclass(frozen=True, slots=True)
class PreviewImage:
    """One published image: ``seq`` (1, 2, ...), capture time ``t`` (the frame's, seconds on the
    stream's clock), the JPEG's ``width`` and ``height`` in pixels, and its bytes."""

    seq: int
    t: float
    width: int
    height: int
    jpeg: bytes


class _Handle:
    """A mapping of a slot: what owner, writer and reader share."""

    def __init__(self, shm: Shm, name: str) -> None:
        self._shm = shm
        self._name = name
        self._q: memoryview = shm.buf[:_HEADER_BYTES].cast("q")
        self._d: Any = shm.buf[:_HEADER_BYTES].cast("d")  # typeshed: memoryview stores int only
        self._capacity: int = self._q[_H_CAPACITY]
        self._data = shm.buf[_HEADER_BYTES:_HEADER_BYTES + self._capacity]
        self._state = SlotState.OPEN

    @property
    def name(self) -> str:
        return self._name

    @property
    def state(self) -> SlotState:
        return self._state

    @property
    def capacity(self) -> int:
        """Largest JPEG the slot holds, in bytes."""
        return self._capacity

    def _check_open(self) -> None:
        if self._state is not SlotState.OPEN:
            raise RuntimeError(f"{type(self).__name__} {self._name!r}: expected state open, "
                               f"got {self._state.value}")

    @staticmethod
    def _open(name: str) -> Shm:
        """Map the existing slot ``name``, checking its header."""
        if not isinstance(name, str) or not name.startswith("jointangles-") or not name.endswith("-preview"):
            raise ValueError(f"name: expected a preview slot name jointangles-<instance>-preview "
                             f"(see preview_name), got {name!r}")
        preview_name(name[len("jointangles-"):-len("-preview")])
        try:
            shm = Shm(name)
        except FileNotFoundError:
            raise FileNotFoundError(f"no preview slot named {name!r} (/dev/shm/{name}): "
                                    f"is its owner running?") from None
        head = shm.buf[:_HEADER_BYTES].cast("q") if shm.size >= _HEADER_BYTES else None
        try:
            ok = head is not None and head[_H_MAGIC] == _MAGIC and head[_H_VERSION] == _VERSION \
                and shm.size >= _HEADER_BYTES + head[_H_CAPACITY]
        finally:
            if head is not None:
                head.release()
        if not ok:
            shm.close()
            raise ValueError(f"shared memory {name!r} is not a jointangles preview slot of layout "
                             f"version {_VERSION}")
        return shm

    def close(self) -> None:
        """Unmap the slot in this process (idempotent)."""
        if self._state is SlotState.OPEN:
            self._state = SlotState.CLOSED
            self._data.release()
            self._q.release()
            self._d.release()
            self._shm.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self._name!r}, state={self._state.value})"


class PreviewSlot(_Handle):
    """The owner's handle: creates the slot, and unlinks it on ``close()`` or at exit."""

    def __init__(self, shm: Shm, name: str) -> None:
        super().__init__(shm, name)
        self._pid = os.getpid()
        _OWNED.add(name)
        atexit.register(self.close)

    @classmethod
    def create(cls, instance: str, *, capacity: int = DEFAULT_CAPACITY) -> PreviewSlot:
        """Create the slot ``preview_name(instance)``, replacing a stale one left by a crash.

        Raises ``ValueError`` for a bad instance or capacity, ``FileExistsError`` when a slot of
        that name belongs to another owner that is still running.
        """
        name = preview_name(instance)
        if name in _OWNED:
            raise FileExistsError(f"preview slot {name!r} is already open in this process")
        if isinstance(capacity, bool) or not isinstance(capacity, int) or not 1024 <= capacity <= 64 << 20:
            raise ValueError(f"capacity: expected an integer in [1024, {64 << 20}] bytes, got {capacity!r}")
        size = _HEADER_BYTES + capacity
        try:
            shm = Shm(name, create=True, size=size)
        except FileExistsError:
            _remove_stale(name)
            shm = Shm(name, create=True, size=size)
        head = shm.buf[:_HEADER_BYTES].cast("q")
        for word, value in {_H_VERSION: _VERSION, _H_CAPACITY: capacity, _H_OWNER: os.getpid()}.items():
            head[word] = value
        head[_H_MAGIC] = _MAGIC  # last: a slot with a magic number is complete
        head.release()
        return cls(shm, name)

    def close(self) -> None:
        """Tell readers the slot is closed, unlink it and unmap it (idempotent). Attached
        handles keep their mapping until they close. A forked child never unlinks it."""
        if self._state is SlotState.OPEN:
            atexit.unregister(self.close)
            if os.getpid() == self._pid:
                self._q[_H_CLOSED] = 1
                shm_unlink(self._name)
                _OWNED.discard(self._name)
        super().close()


def _remove_stale(name: str) -> None:
    remove_stale_segment(name, what="preview slot", magic=_MAGIC, header_bytes=_HEADER_BYTES,
                         magic_word=_H_MAGIC, owner_word=_H_OWNER)


class PreviewWriter(_Handle):
    """The one producer of a slot: ``publish`` replaces the image held; it never waits."""

    def __init__(self, shm: Shm, name: str) -> None:
        super().__init__(shm, name)
        q = self._q
        if q[_H_LOCK] & 1:  # a killed writer left it mid-write: drop its torn image
            q[_H_LEN] = 0
            q[_H_LOCK] += 1
        self._seq: int = q[_H_SEQ]
        q[_H_WRITER] = os.getpid()

    @classmethod
    def attach(cls, name: str) -> PreviewWriter:
        """Attach as the slot's writer; ``RuntimeError`` if another live process is one."""
        shm = cls._open(name)
        head = shm.buf[:_HEADER_BYTES].cast("q")
        writer: int = head[_H_WRITER]
        head.release()
        if writer != os.getpid() and pid_alive(writer):
            shm.close()
            raise RuntimeError(f"preview slot {name!r} already has a writer (pid {writer}); "
                               f"a slot has a single producer")
        return cls(shm, name)

    def publish(self, jpeg: bytes, *, t: float, width: int, height: int) -> int:
        """Make ``jpeg`` (captured at ``t``, ``width`` x ``height`` px) the slot's image and
        return its sequence number. ``ValueError`` if it is larger than the slot."""
        self._check_open()
        n = len(jpeg)
        if not 0 < n <= self._capacity:
            raise ValueError(f"preview image: {n} bytes of JPEG, the slot holds 1 to "
                             f"{self._capacity} bytes (PreviewSlot capacity)")
        q = self._q
        seq = self._seq + 1
        lock = q[_H_LOCK]
        q[_H_LOCK] = lock + 1  # odd: writing
        self._data[:n] = jpeg
        q[_H_LEN] = n
        self._d[_H_TIME] = float(t)
        q[_H_WIDTH] = int(width)
        q[_H_HEIGHT] = int(height)
        q[_H_CRC] = zlib.crc32(jpeg)
        q[_H_SEQ] = seq
        q[_H_LOCK] = lock + 2  # even: done
        self._seq = seq
        return seq

    def close(self) -> None:
        """Detach (idempotent); the image stays for the readers."""
        if self._state is SlotState.OPEN and self._q[_H_WRITER] == os.getpid():
            self._q[_H_WRITER] = 0
        super().close()


class PreviewReader(_Handle):
    """A consumer of a slot: ``latest(after=seq)`` polls it (one word read when nothing is new)."""

    def __init__(self, shm: Shm, name: str) -> None:
        super().__init__(shm, name)
        self.torn = 0  # copies discarded because the writer changed the image meanwhile

    @classmethod
    def attach(cls, name: str) -> PreviewReader:
        return cls(cls._open(name), name)

    @property
    def owner_closed(self) -> bool:
        """True once the owner closed the slot (the service is stopping): no image will come."""
        self._check_open()
        return bool(self._q[_H_CLOSED])

    def latest(self, *, after: int = 0) -> PreviewImage | None:
        """The image held, if its sequence number is greater than ``after``; else None (also
        when the writer was rewriting it on every try: poll again)."""
        self._check_open()
        q = self._q
        for _ in range(_RETRIES):
            lock = q[_H_LOCK]
            if lock & 1:
                time.sleep(0)  # the writer is copying; let it finish
                continue
            seq: int = q[_H_SEQ]
            if seq <= after:
                return None
            n: int = q[_H_LEN]
            if not 0 < n <= self._capacity:
                return None  # a killed writer's image was dropped
            t, width, height, crc = self._d[_H_TIME], q[_H_WIDTH], q[_H_HEIGHT], q[_H_CRC]
            jpeg = bytes(self._data[:n])
            if q[_H_LOCK] != lock or zlib.crc32(jpeg) != crc:
                self.torn += 1
                continue
            return PreviewImage(seq=seq, t=float(t), width=int(width), height=int(height), jpeg=jpeg)
        return None


class PreviewPublisher:
    """The worker's side: ``offer`` each estimated image; at most ``max_rate_hz`` of them are
    downscaled to fit ``max_width`` x ``max_height``, encoded as JPEG and published.

    An image the slot cannot hold is skipped and counted (``refused``), never raised: the
    preview must not stop the angles.
    """

    def __init__(self, writer: PreviewWriter, *, max_width: int = 640, max_height: int = 720,
                 quality: int = 70, max_rate_hz: float = 15.0) -> None:
        self.writer = writer
        self.max_width, self.max_height, self.quality = max_width, max_height, quality
        self.interval = 1.0 / max_rate_hz
        self._due = -float("inf")
        self.published = 0
        self.refused = 0

    def offer(self, image: ImageFrame, *, now: float) -> bool:
        """Publish ``image`` if one is due at monotonic time ``now``; True if it was."""
        if now < self._due:
            return False
        # keep the average rate without bursts after a pause
        self._due = self._due + self.interval if now - self._due < self.interval else now + self.interval
        pixels: Any = image.image
        h, w = pixels.shape[:2]
        scale = min(1.0, self.max_width / w, self.max_height / h)
        if scale < 1.0:
            size = (max(1, round(w * scale)), max(1, round(h * scale)))
            pixels = cv2.resize(pixels, size, interpolation=cv2.INTER_AREA)
        ok, encoded = cv2.imencode(".jpg", pixels, [cv2.IMWRITE_JPEG_QUALITY, self.quality])
        data = np.asarray(encoded).tobytes() if ok else b""
        try:
            self.writer.publish(data, t=image.t, width=pixels.shape[1], height=pixels.shape[0])
        except ValueError:
            self.refused += 1
            return False
        self.published += 1
        return True

    def close(self) -> None:
        self.writer.close()
