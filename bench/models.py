"""Benchmark: MediaPipe's lite, full and heavy models (rig and fit) on the bundled clip.

    .venv/bin/python bench/models.py [--frames 600] [--models lite,full,heavy] [--worker --seconds 10]

The clip (service/assets/demo_walk.mp4, 640x360, 161 frames) is decoded once into memory and
fed in order, looping, to one estimator at a time, called from one thread, as the capture
worker calls it (decode is not timed). For each spec ``mediapipe:MODEL:rig`` (the landmark rig)
and ``mediapipe:MODEL`` (the body-model fit) it prints frames/s, p50/p99 ms per frame of the
whole ``estimate`` call, the part inside MediaPipe's graph, and what is beyond the model (the
colour conversion plus the rig or the fit) with its share of the frame; ``found`` is the share
of frames with a person; ``cores`` is process CPU time over wall time (MediaPipe's own threads).
The first 10 frames of each run (model load, first detection) are not counted.

``--worker`` also runs each spec through the real supervised capture worker into the ring
(bench/worker.py's unpaced run): the sustained frames/s with the worker's own timings.
"""

from __future__ import annotations

import argparse
import functools
import os
import platform
import time

import cv2
import numpy as np

from service.capture.estimators import create_estimator
from service.capture.worker import DEMO_CLIP, WorkerConfig
from service.frames import ImageFrame

WARMUP = 10


def clip() -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(DEMO_CLIP))
    images: list[np.ndarray] = []
    try:
        while True:
            ok, image = cap.read()
            if not ok:
                break
            images.append(image)
    finally:
        cap.release()
    if not images:
        raise SystemExit(f"could not read {DEMO_CLIP}")
    return images


def run_inline(spec: str, images: list[np.ndarray], frames: int) -> dict[str, object]:
    estimator = create_estimator(spec)
    total: list[float] = []
    model: list[float] = []
    found = 0
    try:
        for i in range(frames + WARMUP):
            frame = ImageFrame(image=images[i % len(images)], t=i / 30.0, index=i)
            if i == WARMUP:
                wall0, cpu0 = time.perf_counter(), time.process_time()
            t0 = time.perf_counter()
            out = estimator.estimate(frame)
            dt = time.perf_counter() - t0
            if i < WARMUP:
                continue
            total.append(dt)
            model.append(getattr(estimator, "last_model_s", None) or float("nan"))
            found += out.valid
        wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
        name = estimator.info.estimator
    finally:
        estimator.close()
    t_ms, m_ms = np.array(total) * 1e3, np.array(model) * 1e3
    beyond = t_ms - m_ms
    return {"spec": spec, "name": name, "fps": len(total) / wall, "p50": np.percentile(t_ms, 50),
            "p99": np.percentile(t_ms, 99), "model_p50": np.nanpercentile(m_ms, 50),
            "beyond_p50": np.nanpercentile(beyond, 50), "beyond_share": np.nansum(beyond) / t_ms.sum(),
            "found": found / len(total), "cores": cpu / wall}


def run_worker(spec: str, seconds: float) -> dict[str, object]:
    """bench/worker.py's run (unpaced) with the worker's estimator set to ``spec``."""
    import worker as worker_bench  # bench/worker.py: `python bench/models.py` puts bench/ on sys.path

    # bench/worker.py builds WorkerConfig(source="demo", loop=True, pace=...) with the default
    # estimator; give it the spec without copying its supervisor loop.
    worker_bench.WorkerConfig = functools.partial(WorkerConfig, estimator=spec)
    try:
        return worker_bench.run(False, seconds)
    finally:
        worker_bench.WorkerConfig = WorkerConfig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=600, help="frames per spec after warm-up (default 600)")
    ap.add_argument("--models", default="lite,full,heavy", help="comma-separated (default lite,full,heavy)")
    ap.add_argument("--worker", action="store_true", help="also through the real capture worker")
    ap.add_argument("--seconds", type=float, default=10.0, help="per spec with --worker (default 10)")
    args = ap.parse_args()
    models = [m.strip() for m in args.models.split(",") if m.strip()]
    specs = [s for m in models for s in (f"mediapipe:{m}:rig", f"mediapipe:{m}")]
    cpu = platform.processor() or platform.machine()
    print(f"{cpu}, {os.cpu_count()} CPUs, Python {platform.python_version()}, cv2 {cv2.__version__}; "
          f"{DEMO_CLIP.name}, {args.frames} frames per spec, estimate() from one thread; "
          f"load average {os.getloadavg()[0]:.1f} at start")
    images = clip()
    print(f"{'spec':<22}{'estimator':<22}{'fps':>7}{'p50 ms':>8}{'p99 ms':>8}{'model':>8}"
          f"{'beyond':>8}{'share':>7}{'found':>7}{'cores':>6}")
    for spec in specs:
        r = run_inline(spec, images, args.frames)
        print(f"{r['spec']:<22}{r['name']:<22}{r['fps']:>7.1f}{r['p50']:>8.1f}{r['p99']:>8.1f}"
              f"{r['model_p50']:>8.1f}{r['beyond_p50']:>8.1f}{r['beyond_share']:>7.0%}{r['found']:>7.0%}"
              f"{r['cores']:>6.1f}", flush=True)
    print("model: p50 ms inside MediaPipe's graph; beyond: p50 ms of the rest of estimate() (colour "
          "conversion + rig or fit); share: beyond's part of all estimate() time")
    if args.worker:
        print(f"\nthrough the capture worker (unpaced, {args.seconds:.0f} s per spec; ms p50 / p99):")
        for spec in specs:
            w = run_worker(spec, args.seconds)
            print(f"{spec:<22}{w['fps']:>7.1f} frames/s into the ring; estimator {fmt(w['estimate_ms'])}, "
                  f"inside MediaPipe {fmt(w['model_ms'])}, beyond the model {fmt(w['overhead_ms'])}",
                  flush=True)


def fmt(pair: object) -> str:
    if not isinstance(pair, tuple):
        return "n/a"
    return f"{pair[0]:.1f} / {pair[1]:.1f}"


if __name__ == "__main__":
    main()
