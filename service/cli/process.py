"""Offline processing: a whole video file through an estimator and the extractor, no dropping.

The same estimator and ``core`` extraction as the live worker, but every frame is processed in
order, as fast as the machine allows, with the file's media timestamps as times.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.extractor import AngleSeries, extract_batch
from core.filters import FilterSpec
from core.io.recording import Recording
from core.tables import Table, load_table
from service.capture.estimators.base import Estimator
from service.capture.sources import FileSource, SourceState
from service.frames import RotationFrame, recording_of

__all__ = ["ProcessResult", "estimate_file", "process_file", "recording_from_frames"]


@dataclass(frozen=True, slots=True)
class ProcessResult:
    """What ``process_file`` did: the angle series, the raw frames' recording and timings."""

    series: AngleSeries
    recording: Recording
    table: Table
    frames: int
    valid: int
    seconds: float


def estimate_file(path: str | Path, estimator: Estimator, *, max_frames: int | None = None
                  ) -> list[RotationFrame]:
    """Every frame of the video at ``path`` through ``estimator``, in order (media times)."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such video file")
    out: list[RotationFrame] = []
    with FileSource(p, loop=False) as source:
        while max_frames is None or len(out) < max_frames:
            frame = source.read(timeout=5.0)
            if frame is None:
                health = source.health()
                if health.state is SourceState.ENDED:
                    break
                raise OSError(f"{p}: reading stopped ({health.state.value}: {health.last_error})")
            out.append(estimator.estimate(frame))
    if not out:
        raise OSError(f"{p}: no frame could be read")
    return out


def recording_from_frames(frames: list[RotationFrame], *, source: str = "") -> Recording:
    """The frames as a ``core.io.recording.Recording`` (NaN where no pose was found)."""
    info = frames[0].info
    K = len(info.keypoint_names)
    has_root = any(f.root is not None for f in frames)
    nan3 = np.full(3, np.nan)
    return recording_of(
        info, R=np.stack([f.R for f in frames]), t=np.array([f.t for f in frames]),
        root=np.stack([f.root if f.root is not None else nan3 for f in frames]) if has_root else None,
        keypoints=np.stack([f.keypoints if f.keypoints is not None else np.full((K, 3), np.nan)
                            for f in frames]) if K else None,
        confidence=np.stack([f.confidence if f.confidence is not None else np.zeros(len(info.segments))
                             for f in frames]),
        source=source)


def process_file(path: str | Path, estimator: Estimator, *, table: str | Table | None = None,
                 filter: FilterSpec | None = None, max_frames: int | None = None) -> ProcessResult:
    """Estimate every frame of ``path`` and extract the table's angles (the estimator's table
    unless ``table`` is given)."""
    start = time.perf_counter()
    frames = estimate_file(path, estimator, max_frames=max_frames)
    rec = recording_from_frames(frames, source=f"{estimator.info.estimator} on {Path(path).name}")
    tab = table if isinstance(table, Table) else load_table(table or estimator.info.table)
    series = extract_batch(tab, rec.R, rec.t, segments=rec.segments, root=rec.root, rest=rec.rest,
                           up=rec.up, filter=filter)
    return ProcessResult(series=series, recording=rec, table=tab, frames=len(frames),
                         valid=sum(f.valid for f in frames), seconds=time.perf_counter() - start)


