"""A console consumer of the ring: live angles and worker health as text, once a second.

``python -m service run`` uses it until the web service exists: supervisor -> worker process ->
ring -> ``core.extractor.AngleExtractor`` -> stdout. The extractor is rebuilt whenever the stream
changes (another estimator or table).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

from core.extractor import AngleFrame
from service.capture.supervisor import WorkerHealth, WorkerSupervisor
from service.capture.worker import WorkerConfig
from service.server.live import StreamExtractor

__all__ = ["run_console"]

SHOWN = ("hip_flexion_r", "hip_flexion_l", "knee_angle_r", "knee_angle_l", "ankle_angle_r",
         "ankle_angle_l", "lumbar_extension", "elbow_flex_r", "elbow_flex_l")


def _line(health: WorkerHealth, frame: AngleFrame | None, names: list[str], clinical: bool) -> str:
    r = health.report
    parts = [f"[{health.state.value}]"]
    if r is not None:
        est = "" if r.estimate_ms is None else f" est {r.estimate_ms[0]:.0f}/{r.estimate_ms[1]:.0f} ms"
        parts.append(f"{r.fps_out:4.1f} fps{est} in {r.frames_in} out {r.frames_out} dropped {r.dropped}")
        if r.source is not None and r.source.state.value != "live":
            parts.append(f"source {r.source.state.value}: {r.source.last_error}")
    if health.last_error:
        parts.append(f"last error: {health.last_error.splitlines()[-1][:120]}")
    if frame is not None:
        if not frame.valid:
            parts.append(f"no angles ({frame.reason})")
        else:
            shown = [(n, frame.angles[names.index(n)]) for n in SHOWN if n in names]
            vals = [f"{n}={v:.0f}" for n, v in shown if not math.isnan(v)]
            parts.append(" ".join(vals) + ("" if clinical else "  (NOT VALIDATED: not for clinical use)"))
    return "  ".join(parts)


def run_console(config: WorkerConfig, *, seconds: float | None = None, instance: str = "console",
                out: Callable[[str], None] = print) -> int:
    """Run the worker for ``config`` and print a status line a second until ``seconds`` or Ctrl-C."""
    with WorkerSupervisor(config, instance=instance) as sup:
        reader = sup.reader()
        stream = StreamExtractor()
        last: AngleFrame | None = None
        frames = 0
        start = next_line = time.monotonic()
        sup.start()
        try:
            while seconds is None or time.monotonic() - start < seconds:
                for frame in reader.read_new()[0]:
                    last = stream.update(frame)[1]
                    frames += 1
                if time.monotonic() >= next_line:
                    ex, table = stream.filtered, stream.table
                    names = [] if ex is None else [c.name for c in ex.channels]
                    out(_line(sup.health(), last, names, table is not None and table.is_clinical))
                    next_line += 1.0
                time.sleep(0.01)
        except KeyboardInterrupt:
            pass
        finally:
            reader.close()
    return frames
