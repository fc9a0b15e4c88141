"""Benchmark: the bundled clip through the supervised MediaPipe worker into the ring buffer.

    .venv/bin/python bench/worker.py [--seconds 20]

Two runs of the real worker process (source: service/assets/demo_walk.mp4, 640x360, looping;
estimator: MediaPipe Pose full on the CPU), read by this process from the shared-memory ring:

1. unpaced: frames are decoded as fast as the worker takes them: the sustained throughput;
2. paced at the clip's 30 fps, as a camera delivers them: frames out per second and how many the
   newest-frame policy dropped.

Per run it prints frames/s arriving in the ring, and the worker's own timings (ms, p50/p99 over
its last 300 frames): the estimator call, the part inside MediaPipe's graph, and the worker
overhead beyond the model (colour conversion, landmark rig, packing, ring write; decode aside).
"""

from __future__ import annotations

import argparse
import os
import platform
import time

from service.capture.supervisor import WorkerState, WorkerSupervisor
from service.capture.worker import WorkerConfig


def run(pace: bool, seconds: float) -> dict[str, object]:
    config = WorkerConfig(source="demo", loop=True, pace=pace)
    with WorkerSupervisor(config, instance=f"bench-{os.getpid()}") as sup:
        reader = sup.reader()
        sup.start()
        while sup.health().state is not WorkerState.RUNNING:  # model load, first frame
            time.sleep(0.05)
            if sup.health().state is WorkerState.BACKOFF:
                raise SystemExit(f"worker failed: {sup.health().last_error}")
        time.sleep(2.0)  # warm-up
        reader.read_new()
        start_report = sup.health().report
        t0 = time.monotonic()
        frames = missed = 0
        while time.monotonic() - t0 < seconds:
            new, lost = reader.read_new()
            frames += len(new)
            missed += lost
            time.sleep(0.01)
        elapsed = time.monotonic() - t0
        end = sup.health().report
        reader.close()
    assert start_report is not None and end is not None
    return {
        "fps": frames / elapsed, "frames": frames, "missed_by_reader": missed,
        "dropped": end.dropped - start_report.dropped,
        "frames_in": end.frames_in - start_report.frames_in,
        "estimate_ms": end.estimate_ms, "model_ms": end.model_ms, "overhead_ms": end.overhead_ms,
    }


def fmt(pair: object) -> str:
    if not isinstance(pair, tuple):
        return "n/a"
    return f"{pair[0]:.2f} / {pair[1]:.2f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    args = ap.parse_args()
    cpu = platform.processor() or platform.machine()
    print(f"{cpu}, {os.cpu_count()} CPUs, Python {platform.python_version()}")
    for pace in (False, True):
        r = run(pace, args.seconds)
        label = "paced at 30 fps (camera-like)" if pace else "unpaced (throughput)"
        print(f"{label}: {r['fps']:.1f} frames/s into the ring over {args.seconds:.0f} s "
              f"({r['frames']} frames; source delivered {r['frames_in']}, newest-frame policy dropped "
              f"{r['dropped']}; reader missed {r['missed_by_reader']})")
        print(f"  estimator p50/p99 {fmt(r['estimate_ms'])} ms; inside MediaPipe {fmt(r['model_ms'])} ms; "
              f"worker overhead beyond the model {fmt(r['overhead_ms'])} ms")


if __name__ == "__main__":
    main()
