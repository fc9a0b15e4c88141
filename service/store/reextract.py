"""A stored session as a ``core.io.recording.Recording``, to extract its angles again later
(e.g. with a better calibration table: ``core.extractor.extract_batch``)."""

from __future__ import annotations

import numpy as np

from core.io.recording import Recording
from service.frames import recording_of
from service.store.base import Store

__all__ = ["series_as_recording"]


def series_as_recording(store: Store, session_id: str) -> Recording:
    """The session's raw rotations, times, root and keypoints with its stream's segments, rest
    pose, up axis and table id. Rotations come back as float64 from the stored float32
    (about 1e-7 relative); frames stored as invalid keep whatever rotations they had (NaN
    for a missing pose), so a new extraction judges them afresh."""
    session = store.get_session(session_id)
    stream = session.stream
    if stream is None:
        raise ValueError(f"session {session_id}: expected a started session (one with a stream "
                         f"layout), got one that was never started ({session.state.value})")
    series = store.read_series(session_id)
    keypoints = series.keypoints if stream.keypoint_names else None
    source = str(session.provenance.get("source", ""))
    return recording_of(
        stream, R=series.R.astype(np.float64), t=series.t.copy(),
        root=None if series.root is None else series.root.astype(np.float64),
        keypoints=None if keypoints is None else keypoints.astype(np.float64),
        source=f"jointangles session {session_id} ({stream.estimator}{'; ' + source if source else ''})")
