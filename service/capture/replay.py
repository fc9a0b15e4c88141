"""Replay of a recorded rotation stream (``core.io.recording`` ``.npz``) as live ``RotationFrame``s.

Lets the service run without a camera and tests drive it deterministically. Frames come out
at their recorded times divided by ``speed`` (``speed=0``: as fast as asked). With ``loop`` the
recording starts again and its times go on after the last one plus one median interval, so a
downstream filter sees one continuous stream.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from core.io.recording import Recording, load_recording
from core.tables import load_table
from service.frames import RotationFrame, stream_info_of

__all__ = ["ReplayProducer"]


class ReplayProducer:
    """Yields one recording's frames in order; ``next`` returns None once it is exhausted.

    ``table`` names the calibration table (default: the recording's ``table`` key).
    """

    def __init__(self, recording: str | Path | Recording, *, speed: float = 1.0, loop: bool = False,
                 table: str | None = None) -> None:
        rec = recording if isinstance(recording, Recording) else load_recording(recording)
        table_id = table or rec.table
        if table_id is None:
            raise ValueError("replay: the recording names no table; pass table=")
        if speed < 0 or not np.isfinite(speed):
            raise ValueError(f"replay: speed must be >= 0 (0 = as fast as possible), got {speed}")
        tab = load_table(table_id)
        self.recording = rec
        self.speed = speed
        self.loop = loop
        self.info = stream_info_of(rec, estimator="replay", table=tab)
        dt = np.diff(rec.t)
        self._period = float(rec.t[-1] - rec.t[0] + (np.median(dt) if len(dt) else 1 / 30))
        self._i = 0
        self._pass = 0
        self._start: float | None = None

    def next(self, timeout: float | None = None) -> RotationFrame | None:
        """The next frame, waiting (at most ``timeout`` s) until its replay time has come."""
        rec = self.recording
        if self._i >= rec.n_frames:
            if not self.loop:
                return None
            self._i, self._pass = 0, self._pass + 1
        t = float(rec.t[self._i]) + self._pass * self._period
        if self.speed > 0:
            now = time.monotonic()
            if self._start is None:
                self._start = now - (t - float(rec.t[0])) / self.speed
            wait = self._start + (t - float(rec.t[0])) / self.speed - now
            if wait > 0:
                if timeout is not None and wait > timeout:
                    time.sleep(timeout)
                    return None
                time.sleep(wait)
        frame = self._frame(self._i, t)
        self._i += 1
        return frame

    def _frame(self, i: int, t: float) -> RotationFrame:
        rec = self.recording
        R = rec.R[i]
        valid = bool(np.isfinite(R).all())
        root = None if rec.root is None or not np.isfinite(rec.root[i]).all() else rec.root[i]
        return RotationFrame(
            info=self.info, t=t, R=R, root=root,
            keypoints=None if rec.keypoints is None else rec.keypoints[i],
            confidence=None if rec.confidence is None else rec.confidence[i],
            valid=valid, reason="" if valid else "no pose in the recording", index=i)

    def close(self) -> None:
        """Nothing to release (symmetry with image pipelines)."""
