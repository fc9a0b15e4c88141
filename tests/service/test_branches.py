"""The bundled demo clip through MediaPipe and ``service.cli.process``: no angle beyond a
half-turn, filtered or not, batch or streaming (the unwrapping re-anchors to plausible branches).

Before the joint-limit rule the unfiltered left shoulder adduction reached -182 degrees on this
clip (a glitch frame continued onto the next branch); a long live session carried the ankle a
full turn away (208..434 degrees).
"""

from __future__ import annotations

import numpy as np
import pytest

from core.extractor import AngleExtractor, extract_batch
from core.filters import FilterSpec
from service.capture.estimators.mediapipe import MediaPipePoseEstimator
from service.capture.worker import DEMO_CLIP
from service.cli.process import ProcessResult, process_file

OFF = FilterSpec(kind="none")


@pytest.fixture(scope="module")
def raw() -> ProcessResult:
    with MediaPipePoseEstimator() as estimator:
        return process_file(DEMO_CLIP, estimator, filter=OFF)


def test_no_angle_of_the_demo_clip_is_beyond_a_half_turn(raw: ProcessResult) -> None:
    rec = raw.recording
    kw = dict(segments=rec.segments, root=rec.root, rest=rec.rest, up=rec.up)
    filtered = extract_batch(raw.table, rec.R, rec.t, **kw)  # what `service process` writes
    ex = AngleExtractor(raw.table, segments=rec.segments, rest=rec.rest, up=rec.up, filter=OFF)
    roots = rec.root if rec.root is not None else [None] * len(rec.t)
    live = np.array([ex.update(R, t, root).angles for R, t, root in zip(rec.R, rec.t, roots, strict=True)])
    for name, angles in (("unfiltered", raw.series.angles), ("filtered", filtered.angles), ("live", live)):
        assert np.isfinite(angles).any(axis=1).mean() > 0.8, name
        worst = np.abs(np.nan_to_num(angles, nan=0.0)).max(axis=0)
        names = [c.name for c in raw.series.channels]
        beyond = {n: round(float(w), 1) for n, w in zip(names, worst, strict=True) if w > 180.0}
        assert not beyond, f"{name}: beyond +-180 degrees: {beyond}"
    np.testing.assert_allclose(live, raw.series.angles, atol=1e-9, rtol=0)
