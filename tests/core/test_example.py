"""The bundled example recordings are what their generators say they are."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from core.analysis.summary import summarise
from core.extractor import extract_batch
from core.filters import FilterSpec
from core.io.recording import load_recording
from core.tables import load_table

ROOT = Path(__file__).parents[2]


def generator(name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, ROOT / "examples" / f"{name}.py")
    assert spec and spec.loader
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("name", ["squat_soma", "walk_soma"])
def test_example_matches_its_generator(name: str) -> None:
    built = generator(f"make_{name}").build()
    shipped = load_recording(ROOT / "examples" / f"{name}.npz")
    assert shipped.segments == built.segments and shipped.source == built.source
    np.testing.assert_allclose(shipped.R, built.R, atol=1e-6)  # stored as float32; NaN where nobody is
    np.testing.assert_array_equal(shipped.t, built.t)
    assert shipped.root is not None and built.root is not None
    np.testing.assert_allclose(shipped.root, built.root)


def test_the_walk_example_is_summarised_as_a_walk() -> None:
    gen = generator("make_walk_soma")
    rec = load_recording(ROOT / "examples" / "walk_soma.npz")
    assert rec.root is not None
    series = extract_batch(load_table("soma_gemx"), rec.R, rec.t, segments=rec.segments, root=rec.root,
                           rest=rec.rest, filter=FilterSpec(kind="none"))
    gone = rec.t >= gen.STAND_S + gen.WALK_S
    assert not series.valid[gone].any() and series.valid[~gone].all()
    assert all("no pose" in (r or "") for r in np.array(series.reasons, dtype=object)[gone])
    s = summarise(series.t, series.angles, series.channels, valid=series.valid, root=rec.root, up=gen.UP,
                  activity="gait screening")
    assert s.analysed == "walking" and s.gait is not None
    g = s.gait
    assert g.cadence_steps_per_min == pytest.approx(gen.CADENCE, rel=0.1)
    assert g.steps >= 10 and g.left_right_phase == pytest.approx(0.5, abs=0.05)
    assert g.right is not None and g.left is not None
    for side in (g.right, g.left):
        for joint in ("knee_angle", "hip_flexion"):
            wave = side.waveforms[f"{joint}_{side.side}"]
            assert len(wave.mean) == len(wave.sd) == 101 and wave.cycles >= 3
    assert g.right.knee_rom_deg > g.left.knee_rom_deg + 3.0  # swing peaks 62 vs 56 degrees
    assert g.knee_rom_symmetry_pct == pytest.approx(10.0, abs=3.0)
    assert g.hip_rom_symmetry_pct == pytest.approx(0.0, abs=1.5)
    # the speed is over the gait cycles: the 1.5 s of standing before them does not count ...
    assert g.walking_speed_m_s == pytest.approx(gen.SPEED_M_S, abs=0.08)
    # ... and the generator's 1.2 m/s over the walk itself
    walking = (rec.t >= gen.STAND_S + gen.RAMP_S) & ~gone
    part = summarise(series.t[walking], series.angles[walking], series.channels, root=rec.root[walking],
                     up=gen.UP, activity="walking")
    assert part.gait is not None and part.gait.walking_speed_m_s == pytest.approx(gen.SPEED_M_S, abs=0.05)
