"""Offline processing: a whole video file through an estimator and the extractor, no dropping.

The same estimator and ``core`` extraction as the live worker, but every frame is processed in
order, as fast as the machine allows, with the file's media timestamps as times. For the
body-model fit (``MediaPipeFitEstimator``) the default ``mode="offline"`` fits the whole
recording at once (``core.bodyfit.fit_sequence``: dimensions from every frame, forward and
backward passes); ``mode="live"`` runs the causal fit exactly as the live worker does.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.bodyfit import fit_sequence
from core.extractor import AngleSeries, extract_batch
from core.filters import FilterSpec
from core.io.recording import Recording
from core.tables import Table, load_table
from service.capture.estimators.base import Estimator
from service.capture.estimators.mediapipe_fit import MediaPipeFitEstimator, observation_of, rotation_frame
from service.capture.sources import FileSource, SourceState
from service.frames import ImageFrame, RotationFrame, recording_of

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


MODES = ("offline", "live")


def _frames(path: str | Path, max_frames: int | None) -> Iterator[ImageFrame]:
    """The video's frames in order (media times); OSError when reading stops early."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such video file")
    n = 0
    with FileSource(p, loop=False) as source:
        while max_frames is None or n < max_frames:
            frame = source.read(timeout=5.0)
            if frame is None:
                health = source.health()
                if health.state is SourceState.ENDED:
                    break
                raise OSError(f"{p}: reading stopped ({health.state.value}: {health.last_error})")
            n += 1
            yield frame
    if n == 0:
        raise OSError(f"{p}: no frame could be read")


def estimate_file(path: str | Path, estimator: Estimator, *, max_frames: int | None = None,
                  mode: str = "offline") -> list[RotationFrame]:
    """Every frame of the video at ``path`` through ``estimator``, in order (media times);
    ``mode`` (see module docstring) matters for the body-model fit only."""
    if mode not in MODES:
        raise ValueError(f"mode: expected one of {MODES}, got {mode!r}")
    if mode == "live" and getattr(estimator, "offline_only", False):
        raise ValueError(f"{estimator.info.estimator}: offline only (two models a frame are too slow for "
                         "live work); use --mode offline or a single model")
    if mode == "offline" and isinstance(estimator, MediaPipeFitEstimator):
        return _fit_offline(path, estimator, max_frames)
    return [estimator.estimate(frame) for frame in _frames(path, max_frames)]


def _fit_offline(path: str | Path, estimator: MediaPipeFitEstimator, max_frames: int | None
                 ) -> list[RotationFrame]:
    """MediaPipe on every frame first, then the fit over the whole recording."""
    times, indices, marks = [], [], []
    for frame in _frames(path, max_frames):
        times.append(frame.t)
        indices.append(frame.index)
        marks.append(estimator.landmarker.detect(frame.image))
    observations = [None if lm is None else observation_of(lm, camera=estimator.camera,
                                                           focal_factor=estimator.focal_factor)
                    for lm in marks]
    fits = fit_sequence(np.array(times), observations, settings=estimator.settings)
    info = estimator.info
    return [RotationFrame.missing(info, t, "no person found", index=i) if lm is None
            else rotation_frame(info, fit, lm, t=t, index=i)
            for t, i, lm, fit in zip(times, indices, marks, fits, strict=True)]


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
                 filter: FilterSpec | None = None, max_frames: int | None = None,
                 mode: str = "offline") -> ProcessResult:
    """Estimate every frame of ``path`` and extract the table's angles (the estimator's table
    unless ``table`` is given)."""
    start = time.perf_counter()
    frames = estimate_file(path, estimator, max_frames=max_frames, mode=mode)
    rec = recording_from_frames(frames, source=f"{estimator.info.estimator} on {Path(path).name}")
    tab = table if isinstance(table, Table) else load_table(table or estimator.info.table)
    series = extract_batch(tab, rec.R, rec.t, segments=rec.segments, root=rec.root, rest=rec.rest,
                           up=rec.up, filter=filter)
    return ProcessResult(series=series, recording=rec, table=tab, frames=len(frames),
                         valid=sum(f.valid for f in frames), seconds=time.perf_counter() - start)


