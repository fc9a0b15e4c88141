"""Extraction speed: streaming ``update`` latency and batch throughput, full SOMA table.

Run: ``.venv/bin/python bench/extract.py``; it pins itself to one CPU core (Linux) so the
figures are one-core figures, and every printed line says how it was measured. Inputs:

- ``sinusoid shallow`` / ``sinusoid deep``: 12 segments whose world rotation vectors follow
  one sinusoid per axis (amplitude uniform in 10..30 or 10..60 degrees, 0.2..1.5 Hz, random
  phase), at 60 Hz, filter off, no root. Deep motion swings past 90 degrees and through
  half-turns, which is where the unwrapping has work to do.
- ``squats``: a synthetic squat set built through the table's inverse (``core.synthetic``),
  at 30 Hz, with root positions so the pelvis-rotation path runs too, default 6 Hz filter.

Streaming: median and 99th percentile of one ``update`` (input checks, decomposition,
unwrapping, combination, filter, pelvis) on the squats. Batch: frames per second of
``extract_batch``, best of ``--repeats`` runs.
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable

import numpy as np

from core.extractor import AngleExtractor, extract_batch
from core.filters import FilterSpec
from core.rotations import matrix_from_rotvec
from core.synthetic import pose_from_angles, squat_angles, walking_path
from core.tables import load_table

Input = tuple[list[str], np.ndarray, np.ndarray, np.ndarray | None]


def squat_input(n: int, fs: float = 30.0) -> Input:
    table = load_table("soma_gemx")
    segments = list(table.skeleton.roles.values())
    t = np.arange(n) / fs
    R = pose_from_angles(table, squat_angles(t, reps=max(1, n // 90), duration_s=n / fs),
                         segments=segments)
    root, _ = walking_path(t, speed=1.2)
    return segments, t, R, root


def sinusoid_input(n: int, max_amplitude_deg: float, fs: float = 60.0, seed: int = 0) -> Input:
    """World rotation vectors ``A sin(2 pi f t + p)`` per segment and axis, A in 10..max degrees."""
    segments = list(load_table("soma_gemx").skeleton.roles.values())
    rng = np.random.default_rng(seed)
    shape = (len(segments), 3)
    amp = np.radians(rng.uniform(10.0, max_amplitude_deg, shape))
    freq = rng.uniform(0.2, 1.5, shape)
    phase = rng.uniform(0.0, 2 * np.pi, shape)
    t = np.arange(n) / fs
    rotvec = amp * np.sin(2 * np.pi * freq * t[:, None, None] + phase)
    return segments, t, matrix_from_rotvec(rotvec), None


def bench_stream(n: int) -> np.ndarray:
    table = load_table("soma_gemx")
    segments, t, R, root = squat_input(n)
    assert root is not None
    rest = np.broadcast_to(np.eye(3), (len(segments), 3, 3))
    ex = AngleExtractor(table, segments=segments, rest=rest)
    times = np.empty(n)
    clock = time.perf_counter
    for i in range(n):
        t0 = clock()
        ex.update(R[i], t[i], root[i])
        times[i] = clock() - t0
    return times[n // 10:]  # drop warm-up


def bench_batch(make: Callable[[], Input], filter: FilterSpec | None, repeats: int) -> float:
    """Frames per second of ``extract_batch``, the best of ``repeats`` runs."""
    table = load_table("soma_gemx")
    segments, t, R, root = make()
    rest = np.broadcast_to(np.eye(3), (len(segments), 3, 3))
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        extract_batch(table, R, t, segments=segments, rest=rest, root=root, filter=filter)
        best = min(best, time.perf_counter() - t0)
    return len(t) / best


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--frames", type=int, default=20000, help="streaming frames")
    parser.add_argument("--batch-frames", type=int, default=50000)
    parser.add_argument("--repeats", type=int, default=2, help="batch runs; the best is reported")
    parser.add_argument("--no-pin", action="store_true", help="do not pin to one CPU core")
    parser.add_argument("--no-stream", action="store_true", help="skip the streaming figure")
    args = parser.parse_args()
    pinned = not args.no_pin and hasattr(os, "sched_setaffinity")
    if pinned:
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    cores = "one core" if pinned else "unpinned"
    if not args.no_stream:
        times = bench_stream(args.frames) * 1e6
        print(f"streaming update, full SOMA table (36 channels, 25 clinical), squats, 6 Hz filter: "
              f"median {np.median(times):.1f} us, p99 {np.percentile(times, 99):.1f} us "
              f"over {len(times)} frames after {args.frames - len(times)} warm-up, {cores}")
    n, reps = args.batch_frames, args.repeats
    off = FilterSpec(kind="none")
    cases: list[tuple[str, Callable[[], Input], FilterSpec | None]] = [
        ("sinusoid shallow (10..30 deg, 60 Hz, filter off)", lambda: sinusoid_input(n, 30.0), off),
        ("sinusoid deep (10..60 deg, 60 Hz, filter off)", lambda: sinusoid_input(n, 60.0), off),
        ("squats (30 Hz, root, 6 Hz filter)", lambda: squat_input(n), None),
    ]
    for label, make, spec in cases:
        fps = bench_batch(make, spec, reps)
        print(f"batch extract_batch, {label}: {fps:,.0f} frames/s over {n} frames, "
              f"best of {reps} runs, {cores}")


if __name__ == "__main__":
    main()
