"""The bundled example recording is what its generator says it is."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

from core.recording import load_recording

ROOT = Path(__file__).parents[2]


def test_example_matches_its_generator() -> None:
    spec = importlib.util.spec_from_file_location("make_squat_soma", ROOT / "examples" / "make_squat_soma.py")
    assert spec and spec.loader
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    built = module.build()
    shipped = load_recording(ROOT / "examples" / "squat_soma.npz")
    assert shipped.segments == built.segments and shipped.source == built.source
    np.testing.assert_allclose(shipped.R, built.R, atol=1e-6)  # stored as float32
    np.testing.assert_array_equal(shipped.t, built.t)
