"""Extraction speed: streaming ``update`` latency and batch throughput, full SOMA table.

Run: ``.venv/bin/python bench/extract.py``; it pins itself to one CPU core (Linux) so the
figures are one-core figures. The input is a synthetic squat set built through the table's
inverse (``core.synthetic``), with root positions so the pelvis-rotation path runs too.
Prints the median and 99th percentile of one ``update`` (input checks, decomposition,
unwrapping, combination, 6 Hz Butterworth, pelvis) and frames per second of ``extract_batch``.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from core.extractor import AngleExtractor, extract_batch
from core.synthetic import pose_from_angles, squat_angles, walking_path
from core.tables import load_table


def make_input(n: int, fs: float = 30.0) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray]:
    table = load_table("soma_gemx")
    segments = list(table.skeleton.roles.values())
    t = np.arange(n) / fs
    R = pose_from_angles(table, squat_angles(t, reps=max(1, n // 90), duration_s=n / fs),
                         segments=segments)
    root, _ = walking_path(t, speed=1.2)
    return segments, t, R, root


def bench_stream(n: int) -> np.ndarray:
    table = load_table("soma_gemx")
    segments, t, R, root = make_input(n)
    rest = np.broadcast_to(np.eye(3), (len(segments), 3, 3))
    ex = AngleExtractor(table, segments=segments, rest=rest)
    times = np.empty(n)
    clock = time.perf_counter
    for i in range(n):
        t0 = clock()
        ex.update(R[i], t[i], root[i])
        times[i] = clock() - t0
    return times[n // 10:]  # drop warm-up


def bench_batch(n: int, repeats: int) -> float:
    table = load_table("soma_gemx")
    segments, t, R, root = make_input(n)
    rest = np.broadcast_to(np.eye(3), (len(segments), 3, 3))
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        extract_batch(table, R, t, segments=segments, rest=rest, root=root)
        best = min(best, time.perf_counter() - t0)
    return n / best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20000, help="streaming frames")
    parser.add_argument("--batch-frames", type=int, default=100000)
    parser.add_argument("--repeats", type=int, default=5, help="batch runs; the best is reported")
    parser.add_argument("--no-pin", action="store_true", help="do not pin to one CPU core")
    args = parser.parse_args()
    if not args.no_pin and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    times = bench_stream(args.frames) * 1e6
    print(f"streaming update, full SOMA table (36 channels, 25 clinical): "
          f"median {np.median(times):.1f} us, p99 {np.percentile(times, 99):.1f} us "
          f"over {len(times)} frames")
    fps = bench_batch(args.batch_frames, args.repeats)
    print(f"batch extract_batch: {fps:,.0f} frames/s over {args.batch_frames} frames")


if __name__ == "__main__":
    main()
