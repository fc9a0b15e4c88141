"""Shared-memory rotation ring: round trips, overwrite, refusals, and real processes (a writer
and a reader at full speed, a killed writer, a killed owner, a clean exit without warnings)."""

from __future__ import annotations

import itertools
import multiprocessing as mp
import os
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from service.frames import RotationFrame, StreamInfo
from service.shm import ring_buffer as rb
from service.shm.ring_buffer import RingReader, RingState, RingWriter, RotationRing, ring_name
from service.shm.segments import Shm, shm_unlink

SHM = Path("/dev/shm")
ROOT = Path(__file__).resolve().parents[2]
_counter = itertools.count()
rng = np.random.default_rng(20260611)

SEGMENTS = tuple(f"seg{i}" for i in range(12))
KEYPOINTS = tuple(f"kp{i}" for i in range(33))
INFO = StreamInfo(estimator="fake", skeleton="soma", table="soma_gemx", segments=SEGMENTS,
                  keypoint_names=KEYPOINTS)


@pytest.fixture
def instance() -> Iterator[Callable[[], str]]:
    """Unique instance names for this test; afterwards none of them is left in /dev/shm."""
    made: list[str] = []

    def make() -> str:
        made.append(f"t{os.getpid()}-{next(_counter)}")
        return made[-1]

    yield make
    left = [ring_name(i) for i in made if (SHM / ring_name(i)).exists()]
    for name in left:
        shm_unlink(name)
    assert not left, f"left in /dev/shm: {left}"


def encoded_frame(seq: int, info: StreamInfo = INFO) -> RotationFrame:
    """A frame whose every value says which sequence number it is."""
    v = float(seq % 65536)
    J, K = len(info.segments), len(info.keypoint_names)
    valid = seq % 3 != 0
    return RotationFrame(info=info, t=float(seq), R=np.full((J, 3, 3), v), root=np.full(3, v),
                         keypoints=np.full((K, 3), v), confidence=np.full(J, v), valid=valid,
                         reason="" if valid else f"r{seq}", index=seq)


def consistent(f: RotationFrame) -> bool:
    seq = f.index
    v = float(seq % 65536)
    assert f.root is not None and f.keypoints is not None and f.confidence is not None
    arrays = (f.R, f.root, f.keypoints, f.confidence)
    return bool(f.t == seq and all((a == v).all() for a in arrays) and f.valid == (seq % 3 != 0)
                and f.reason == ("" if f.valid else f"r{seq}"))


def random_frame(info: StreamInfo, *, root: bool, keypoints: bool, confidence: bool = True,
                 valid: bool = True, reason: str = "", index: int = 5) -> RotationFrame:
    J, K = len(info.segments), len(info.keypoint_names)
    return RotationFrame(
        info=info, t=1234567.123456789, R=rng.normal(size=(J, 3, 3)),
        root=rng.normal(size=3) if root else None,
        keypoints=rng.uniform(0, 1920, size=(K, 3)) if keypoints else None,
        confidence=rng.uniform(size=J) if confidence else None,
        valid=valid, reason=reason, index=index)


def assert_same(got: RotationFrame, sent: RotationFrame) -> None:
    assert got.t == sent.t and got.index == sent.index
    assert got.valid == sent.valid and got.reason == sent.reason
    for a, b in [(got.R, sent.R), (got.root, sent.root), (got.keypoints, sent.keypoints),
                 (got.confidence, sent.confidence)]:
        if b is None:
            assert a is None
        else:
            assert a is not None and a.dtype == np.float64 and a.shape == b.shape
            np.testing.assert_array_equal(a, b.astype(np.float32))


def assert_same_info(a: StreamInfo, b: StreamInfo) -> None:
    assert (a.estimator, a.skeleton, a.table, a.segments, a.keypoint_names, a.up, a.image_size) == \
           (b.estimator, b.skeleton, b.table, b.segments, b.keypoint_names, b.up, b.image_size)
    if b.rest is None:
        assert a.rest is None
    else:
        assert a.rest is not None
        np.testing.assert_array_equal(a.rest, b.rest)


# -- in one process ---------------------------------------------------------------------------

def test_round_trip_and_stream_info(instance: Callable[[], str]) -> None:
    rest = np.stack([np.linalg.qr(rng.normal(size=(3, 3)))[0] for _ in SEGMENTS])
    info = StreamInfo(estimator="sam3d", skeleton="soma", table="soma_gemx", segments=SEGMENTS,
                      keypoint_names=KEYPOINTS, rest=rest, up=(0.0, -1.0, 0.0), image_size=(1280, 720))
    with RotationRing.create(instance()) as ring, RingWriter.attach(ring.name) as w, \
            RingReader.attach(ring.name) as r:
        assert r.latest() is None and r.read_new() == ([], 0)
        assert w.set_stream(info) == 1
        long_reason = "é" * 40  # 80 bytes of UTF-8: cut to 32 characters, never mid-character
        sent = [random_frame(info, root=True, keypoints=True, index=0),
                random_frame(info, root=False, keypoints=False, confidence=False, index=1),
                RotationFrame.missing(info, 2.5, "no person in the image", index=2),
                random_frame(info, root=True, keypoints=False, valid=False, reason=long_reason)]
        assert [w.write(f) for f in sent] == [0, 1, 2, 3]
        got, missed = r.read_new()
        assert missed == 0 and len(got) == 4 and w.write_count == r.write_count == 4
        for g, s in zip(got[:3], sent[:3], strict=True):
            assert_same(g, s)
        assert np.isnan(got[2].R).all()
        assert got[3].reason == "é" * 32 and len(got[3].reason.encode()) == rb.REASON_BYTES
        assert_same_info(got[0].info, info)
        assert r.stream is got[0].info and all(g.info is got[0].info for g in got)  # parsed once
        latest = r.latest()
        assert latest is not None and latest.index == sent[3].index
        # copies, not views of shared memory
        assert got[0].root is not None
        got[0].R[:] = 7.0
        got[0].root[:] = 7.0
        assert not np.shares_memory(got[0].R, r.latest().R)  # type: ignore[union-attr]
        w.write(sent[0])
        again, _ = r.read_new()
        assert_same(again[0], sent[0])


def test_generation_change_skips_the_previous_stream(instance: Callable[[], str]) -> None:
    other = StreamInfo(estimator="mediapipe", skeleton="mp", table="mp", segments=("a", "b"))
    with RotationRing.create(instance()) as ring, RingWriter.attach(ring.name) as w, \
            RingReader.attach(ring.name) as r:
        w.write(encoded_frame(0))  # publishes INFO implicitly
        w.write(encoded_frame(1, StreamInfo(**{f: getattr(INFO, f) for f in INFO.__slots__})))
        frames, _ = r.read_new()
        assert [f.index for f in frames] == [0, 1] and frames[1].info is frames[0].info  # same content
        w.write(encoded_frame(2))
        assert w.set_stream(other) == 2
        assert r.read_new() == ([], 0) and r.latest() is None  # frame 2 is of the old stream
        w.write(encoded_frame(3, other))
        frames, missed = r.read_new()
        assert [f.index for f in frames] == [3] and missed == 0
        assert frames[0].info.segments == ("a", "b") and frames[0].R.shape == (2, 3, 3)
        assert w.write(encoded_frame(4)) == 4  # back to INFO: generation 3
        latest = r.latest()
        assert latest is not None and latest.info.segments == SEGMENTS and consistent(latest)


def test_overwrite_when_reader_is_behind(instance: Callable[[], str]) -> None:
    with RotationRing.create(instance(), slots=4) as ring, RingWriter.attach(ring.name) as w, \
            RingReader.attach(ring.name) as r:
        for seq in range(10):
            assert w.write(encoded_frame(seq)) == seq
        frames, missed = r.read_new()
        assert missed == 6 and [f.index for f in frames] == [6, 7, 8, 9]
        assert all(consistent(f) for f in frames)
        w.write(encoded_frame(10))
        w.write(encoded_frame(11))
        frames, missed = r.read_new()
        assert missed == 0 and [f.index for f in frames] == [10, 11]
        late = RingReader.attach(ring.name)  # starts at the next frame written
        assert late.read_new() == ([], 0)
        assert late.latest() is not None
        late.close()


def test_refuses_oversize_frames_and_bad_shapes(instance: Callable[[], str]) -> None:
    with RotationRing.create(instance(), max_segments=12, max_keypoints=8) as ring, \
            RingWriter.attach(ring.name) as w:
        assert (ring.max_segments, ring.max_keypoints, ring.slots) == (12, 8, 64)
        big = StreamInfo(estimator="x", skeleton="s", table="t", segments=tuple(f"s{i}" for i in range(13)))
        with pytest.raises(ValueError, match=r"13 segments.*max_segments=12"):
            w.set_stream(big)
        with pytest.raises(ValueError, match="max_segments=12"):
            w.write(RotationFrame(info=big, t=0.0, R=np.zeros((13, 3, 3))))
        with pytest.raises(ValueError, match=r"33 names.*max_keypoints=8"):
            w.set_stream(INFO)
        small = StreamInfo(estimator="x", skeleton="s", table="t", segments=SEGMENTS)
        w.set_stream(small)
        with pytest.raises(ValueError, match=r"9 keypoints.*max_keypoints=8"):
            w.write(RotationFrame(info=small, t=0.0, R=np.zeros((12, 3, 3)), keypoints=np.zeros((9, 3))))
        with pytest.raises(ValueError, match=r"R: expected shape \(12, 3, 3\)"):
            w.write(RotationFrame(info=small, t=0.0, R=np.zeros((11, 3, 3))))
        with pytest.raises(ValueError, match=r"root: expected shape \(3,\)"):
            w.write(RotationFrame(info=small, t=0.0, R=np.zeros((12, 3, 3)), root=np.zeros(4)))
        with pytest.raises(ValueError, match=r"confidence: expected shape \(12,\)"):
            w.write(RotationFrame(info=small, t=0.0, R=np.zeros((12, 3, 3)), confidence=np.zeros(3)))
        with pytest.raises(ValueError, match=r"keypoints: expected shape \[K, 3\]"):
            w.write(RotationFrame(info=small, t=0.0, R=np.zeros((12, 3, 3)), keypoints=np.zeros((4, 2))))
        assert w.write_count == 0
        huge = StreamInfo(estimator="x" * 70000, skeleton="s", table="t", segments=("a",))
        with pytest.raises(ValueError, match="metadata holds at most 65536"):
            w.set_stream(huge)


@pytest.mark.parametrize("bad", ["", "A", "a_b", "-a", "a-", "a/b", "x" * 33, "é", 3])
def test_bad_instance_names(bad: Any) -> None:
    with pytest.raises(ValueError, match=r"instance: expected 1-32 characters of \[a-z0-9-\]"):
        RotationRing.create(bad)
    assert ring_name("a") == "jointangles-a-rotations"
    assert ring_name("cam-0" + "x" * 27) == "jointangles-cam-0" + "x" * 27 + "-rotations"


def test_bad_layouts_and_attach_errors(instance: Callable[[], str]) -> None:
    with pytest.raises(ValueError, match=r"slots: expected an integer in \[2, 65536\], got 1"):
        RotationRing.create(instance(), slots=1)
    with pytest.raises(ValueError, match="max_segments"):
        RotationRing.create(instance(), max_segments=0)
    missing = ring_name(instance())
    with pytest.raises(FileNotFoundError, match=r"no rotation ring named .*is its owner running"):
        RingReader.attach(missing)
    with pytest.raises(FileNotFoundError, match="no rotation ring"):
        RingWriter.attach(missing)
    with pytest.raises(ValueError, match="expected a ring name jointangles-<instance>-rotations"):
        RingReader.attach("psm_1234")


def test_wrong_magic_and_version(instance: Callable[[], str]) -> None:
    name = ring_name(instance())
    junk = Shm(name, create=True, size=4096)
    try:
        junk.buf[:8] = b"NOTARING"
        with pytest.raises(ValueError, match="not a jointangles rotation ring: magic b'NOTARING'"):
            RingReader.attach(name)
    finally:
        junk.close()
        shm_unlink(name)
    with RotationRing.create(instance()) as ring:
        raw = Shm(ring.name)  # the bare segment, without the ring's checks
        raw.buf[8:16] = (99).to_bytes(8, "little")
        with pytest.raises(ValueError, match="layout version 99, this code reads version 1"):
            RingWriter.attach(ring.name)
        raw.close()


def test_states_and_use_after_close(instance: Callable[[], str]) -> None:
    ring = RotationRing.create(instance())
    with pytest.raises(FileExistsError, match="already open in this process"):
        RotationRing.create(ring.name.removeprefix("jointangles-").removesuffix("-rotations"))
    w, r = RingWriter.attach(ring.name), RingReader.attach(ring.name)
    assert ring.state is w.state is r.state is RingState.OPEN
    w.write(encoded_frame(0))
    ring.close()
    assert not (SHM / ring.name).exists()
    frames, _ = r.read_new()  # attached handles keep their mapping
    assert len(frames) == 1
    for h in (w, r, ring):
        h.close()
        h.close()
        assert h.state is RingState.CLOSED
    with pytest.raises(RuntimeError, match=r"RingWriter 'jointangles-.*': expected state open, got closed"):
        w.write(encoded_frame(1))
    with pytest.raises(RuntimeError, match="expected state open"):
        r.latest()
    with pytest.raises(RuntimeError, match="expected state open"):
        _ = ring.write_count
    assert "closed" in repr(r)


# -- across processes -------------------------------------------------------------------------

def _write_encoded(name: str, go: Any, seconds: float, out: Any) -> None:
    w = RingWriter.attach(name)
    go.wait(30)
    seq, n = w.write_count, 0
    end = time.monotonic() + seconds
    while n % 256 or time.monotonic() < end:
        assert w.write(encoded_frame(seq)) == seq
        seq, n = seq + 1, n + 1
    w.close()
    out.put({"written": n})


def _read_encoded(name: str, ready: Any, done: Any, out: Any) -> None:
    r = RingReader.attach(name)
    ready.set()
    last, read, missed, torn, disorder, calls, latest_ok = -1, 0, 0, 0, 0, 0, 0
    while True:
        finished = done.is_set()
        frames, m = r.read_new()
        calls += 1
        missed += m
        for f in frames:
            torn += not consistent(f)
            disorder += f.index <= last
            last = f.index
        read += len(frames)
        if calls % 64 == 0:
            newest = r.latest()
            if newest is not None:
                torn += not consistent(newest)
                latest_ok += 1
        if finished:
            break
    out.put({"read": read, "missed": missed, "torn": torn, "disorder": disorder, "calls": calls,
             "latest": latest_ok})


def test_writer_and_reader_processes_at_full_speed(instance: Callable[[], str]) -> None:
    ctx = mp.get_context("spawn")
    with RotationRing.create(instance()) as ring:
        ready, done, go = ctx.Event(), ctx.Event(), ctx.Event()
        wq, rq = ctx.Queue(), ctx.Queue()
        reader = ctx.Process(target=_read_encoded, args=(ring.name, ready, done, rq))
        writer = ctx.Process(target=_write_encoded, args=(ring.name, go, 2.5, wq))
        reader.start()
        writer.start()
        assert ready.wait(30)
        go.set()
        written = wq.get(timeout=60)["written"]
        writer.join(30)
        done.set()
        got = rq.get(timeout=60)
        reader.join(30)
        print(f"\nwriter {written} frames ({written / 2.5:,.0f}/s); reader {got}")
        assert writer.exitcode == 0 and reader.exitcode == 0
        assert got["torn"] == 0 and got["disorder"] == 0
        assert got["read"] + got["missed"] == written == ring.write_count
        assert got["read"] > 1000 and got["latest"] > 0


def test_killed_writer_leaves_the_ring_usable(instance: Callable[[], str]) -> None:
    ctx = mp.get_context("spawn")
    with RotationRing.create(instance(), slots=8) as ring, RingReader.attach(ring.name) as r:
        go, out = ctx.Event(), ctx.Queue()
        go.set()
        writer = ctx.Process(target=_write_encoded, args=(ring.name, go, 60.0, out))
        writer.start()
        deadline = time.monotonic() + 30
        while ring.write_count < 2000 and writer.is_alive() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert ring.write_count >= 2000
        with pytest.raises(RuntimeError, match=rf"already has a writer \(pid {writer.pid}\)"):
            RingWriter.attach(ring.name)
        assert writer.pid is not None
        os.kill(writer.pid, signal.SIGKILL)
        writer.join(10)
        assert writer.exitcode == -signal.SIGKILL
        assert (SHM / ring.name).exists()
        count = ring.write_count
        latest = r.latest()
        assert latest is not None and latest.index == count - 1 and consistent(latest)
        # as if killed mid-write: the slot it was writing keeps an odd lock
        raw = Shm(ring.name)
        lock_at = rb._SLOTS_OFFSET + (count % 8) * rb._Layout(8, 128, 128).slot_size
        lock = raw.buf[lock_at:lock_at + 8].cast("q")
        lock[0] |= 1
        lock.release()
        raw.close()
        r.read_new()
        with RingWriter.attach(ring.name) as w:
            for seq in range(count, count + 20):
                assert w.write(encoded_frame(seq)) == seq
                frames, missed = r.read_new()
                assert missed == 0 and [f.index for f in frames] == [seq] and consistent(frames[0])
        with RingWriter.attach(ring.name):  # the closed writer left no claim
            pass


def _own_and_wait(inst: str, ready: Any) -> None:
    ring = RotationRing.create(inst)
    with RingWriter.attach(ring.name) as w:
        w.write(encoded_frame(0))
    ready.set()
    time.sleep(60)


def test_killed_owner_leaves_a_stale_segment_that_create_replaces(instance: Callable[[], str]) -> None:
    ctx = mp.get_context("spawn")
    inst = instance()
    ready = ctx.Event()
    owner = ctx.Process(target=_own_and_wait, args=(inst, ready))
    owner.start()
    assert ready.wait(30)
    with RingReader.attach(ring_name(inst)) as r, pytest.raises(FileExistsError, match="running owner"):
        assert r.write_count == 1
        RotationRing.create(inst)
    assert owner.pid is not None
    os.kill(owner.pid, signal.SIGKILL)
    owner.join(10)
    assert (SHM / ring_name(inst)).exists()  # nothing removed it
    with RotationRing.create(inst, slots=4) as ring, RingReader.attach(ring.name) as r:
        assert ring.write_count == 0 and r.slots == 4 and r.latest() is None
    assert not (SHM / ring_name(inst)).exists()


def test_processes_exit_without_close_and_without_warnings(instance: Callable[[], str],
                                                            tmp_path: Path) -> None:
    script = tmp_path / "ring_exit.py"
    script.write_text(textwrap.dedent("""
        import multiprocessing as mp, sys
        from service.shm.ring_buffer import RingReader, RingWriter, RotationRing
        from tests.service.test_ring_buffer import encoded_frame

        def child(name):
            w = RingWriter.attach(name)
            for i in range(10):
                w.write(encoded_frame(i))  # exits without close()

        def attacher(name):
            for _ in range(200):
                RingReader.attach(name).close()
            r = RingReader.attach(name)  # never closed

        if __name__ == "__main__":
            ctx = mp.get_context("spawn")
            ring = RotationRing.create(sys.argv[1])
            r = RingReader.attach(ring.name)
            ps = [ctx.Process(target=child, args=(ring.name,))]
            ps += [ctx.Process(target=attacher, args=(ring.name,)) for _ in range(3)]
            for p in ps:
                p.start()
            for p in ps:
                p.join()
            frames, missed = r.read_new()
            codes = [p.exitcode for p in ps]
            assert codes == [0] * 4 and len(frames) == 10 and missed == 0, (codes, len(frames))
            # neither ring nor reader closed: the atexit hook unlinks, the reader unmaps quietly
    """))
    inst = instance()
    env = {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONWARNINGS": "error"}
    proc = subprocess.run([sys.executable, str(script), inst], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=60, check=False)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""
    assert not (SHM / ring_name(inst)).exists()
