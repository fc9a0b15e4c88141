"""Shared-memory rotation ring: cost of one frame through the ring, and cross-process throughput.

Run: ``.venv/bin/python bench/ring_buffer.py``. The per-frame figures come from one process
pinned to one CPU core (Linux): ``write`` then ``read_new`` (or ``latest``) of the same frame,
median and 99th percentile in microseconds, for 12 segments with 33 keypoints (MediaPipe-like)
and for 127 segments with 128 keypoints (SAM 3D Body's joints, keypoints at the ring's limit).
The throughput figure runs a writer process and a reader process (pinned to different cores
when there are two) for a few seconds: the writer rewrites one prebuilt frame as fast as it
can, the reader calls ``read_new`` in a loop; it prints frames/s written and received.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import time
from typing import Any

import numpy as np

from service.frames import RotationFrame, StreamInfo
from service.shm.ring_buffer import RingReader, RingWriter, RotationRing


def make_frame(segments: int, keypoints: int) -> RotationFrame:
    rng = np.random.default_rng(0)
    info = StreamInfo(estimator="bench", skeleton="s", table="t",
                      segments=tuple(f"seg{i}" for i in range(segments)),
                      keypoint_names=tuple(f"kp{i}" for i in range(keypoints)))
    return RotationFrame(info=info, t=123.456, R=rng.normal(size=(segments, 3, 3)), root=rng.normal(size=3),
                         keypoints=rng.uniform(0, 1000, size=(keypoints, 3)),
                         confidence=rng.uniform(size=segments), index=7)


def bench_one(frame: RotationFrame, n: int) -> dict[str, np.ndarray]:
    """Microseconds per call of each step, over ``n`` frames after a warm-up."""
    clock = time.perf_counter
    out = {k: np.empty(n) for k in ("write", "read_new", "write+read_new", "write+latest")}
    with RotationRing.create(f"bench-{os.getpid()}") as ring, RingWriter.attach(ring.name) as w, \
            RingReader.attach(ring.name) as r:
        for _ in range(1000):
            w.write(frame)
            r.read_new()
            r.latest()
        for i in range(n):
            t0 = clock()
            w.write(frame)
            t1 = clock()
            frames, _ = r.read_new()
            t2 = clock()
            out["write"][i], out["read_new"][i], out["write+read_new"][i] = t1 - t0, t2 - t1, t2 - t0
        assert len(frames) == 1
        for i in range(n):
            t0 = clock()
            w.write(frame)
            r.latest()
            out["write+latest"][i] = clock() - t0
    return {k: v * 1e6 for k, v in out.items()}


def _pin(core: int | None) -> None:
    if core is not None and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {core})


def _writer(name: str, core: int | None, go: Any, seconds: float, out: Any) -> None:
    _pin(core)
    frame = make_frame(12, 33)
    with RingWriter.attach(name) as w:
        go.wait(30)
        n, t0 = 0, time.perf_counter()
        end = t0 + seconds
        while True:
            for _ in range(100):
                w.write(frame)
            n += 100
            if time.perf_counter() >= end:
                break
        out.put((n, time.perf_counter() - t0))


def _reader(name: str, core: int | None, ready: Any, done: Any, out: Any) -> None:
    _pin(core)
    with RingReader.attach(name) as r:
        ready.set()
        got = missed = 0
        while True:
            finished = done.is_set()
            frames, m = r.read_new()
            got, missed = got + len(frames), missed + m
            if finished:
                break
        out.put((got, missed))


def bench_processes(seconds: float, pin: bool) -> tuple[float, int, int, int]:
    """(seconds, written, received, missed) for one writer and one reader process."""
    ctx = mp.get_context("spawn")
    cores = sorted(os.sched_getaffinity(0)) if pin and hasattr(os, "sched_getaffinity") else []
    wcore, rcore = (cores[0], cores[1]) if len(cores) >= 2 else (None, None)
    with RotationRing.create(f"bench-{os.getpid()}") as ring:
        ready, done, go, wq, rq = ctx.Event(), ctx.Event(), ctx.Event(), ctx.Queue(), ctx.Queue()
        reader = ctx.Process(target=_reader, args=(ring.name, rcore, ready, done, rq))
        writer = ctx.Process(target=_writer, args=(ring.name, wcore, go, seconds, wq))
        reader.start()
        writer.start()
        ready.wait(30)
        go.set()
        written, elapsed = wq.get(timeout=seconds + 60)
        writer.join()
        done.set()
        received, missed = rq.get(timeout=60)
        reader.join()
    return elapsed, written, received, missed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20000, help="frames per single-process figure")
    parser.add_argument("--seconds", type=float, default=3.0, help="cross-process run length")
    parser.add_argument("--no-pin", action="store_true", help="do not pin to CPU cores")
    args = parser.parse_args()
    pin = not args.no_pin and hasattr(os, "sched_setaffinity")
    all_cores = os.sched_getaffinity(0) if pin else set()
    if pin:
        os.sched_setaffinity(0, {min(all_cores)})
    for segments, keypoints in [(12, 33), (127, 128)]:
        times = bench_one(make_frame(segments, keypoints), args.frames)
        print(f"{segments} segments, {keypoints} keypoints (one process, one core):")
        for step, t in times.items():
            print(f"  {step:15s} median {np.median(t):5.1f} us, p99 {np.percentile(t, 99):5.1f} us")
    if pin:
        os.sched_setaffinity(0, all_cores)
    elapsed, written, received, missed = bench_processes(args.seconds, pin)
    print(f"writer + reader processes, 12 segments, {elapsed:.1f} s: written {written / elapsed:,.0f} "
          f"frames/s, received {received / elapsed:,.0f} frames/s, missed {missed / max(written, 1):.1%}")


if __name__ == "__main__":
    main()
