"""The plausibility rule (docs/conventions.md "Plausibility"): values outside the joint limits
are blanked (NaN) and counted, before and after the filter, the same in streaming and batch, in
the summary and in the motion-file writers."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from core.analysis.summary import summarise
from core.extractor import AngleExtractor, blank_implausible, extract_batch
from core.filters import FilterSpec
from core.io.motfile import read_mot, write_angles
from core.limits import load_joint_limits
from core.synthetic import pose_from_angles, squat_angles
from core.tables import load_table

TABLE = load_table("soma_gemx")
SEGMENTS = list(TABLE.skeleton.roles.values())
REST = np.broadcast_to(np.eye(3), (len(SEGMENTS), 3, 3)).copy()
NAMES = [c.name for c in TABLE.channels]
KNEE = NAMES.index("knee_angle_r")
SPIKES = (90, 91, 92, 200)  # knee hyperextended to -60 degrees: outside [-30, 170]


def squat_with_spikes(n: int = 360, value: float = -60.0) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    t = np.arange(n) / 60.0
    targets = squat_angles(t, reps=3, duration_s=n / 60.0)
    knee = np.array(targets["knee_angle_r"], dtype=np.float64)
    knee[list(SPIKES)] = value
    targets["knee_angle_r"] = knee
    R = pose_from_angles(TABLE, targets, segments=SEGMENTS, rest=REST)
    return t, R, targets


def test_a_value_outside_its_limits_is_blanked_and_counted_streaming_and_batch() -> None:
    t, R, _ = squat_with_spikes()
    for spec in (FilterSpec(kind="none"), FilterSpec(), FilterSpec(kind="one_euro")):
        series = extract_batch(TABLE, R, t, segments=SEGMENTS, rest=REST, filter=spec)
        assert series.valid.all(), "blanking is not rejection"
        assert np.isnan(series.angles[list(SPIKES), KNEE]).all()
        assert series.implausible[list(SPIKES), KNEE].all()
        assert series.implausible_counts["knee_angle_r"] == len(SPIKES)
        assert sum(series.implausible_counts.values()) == len(SPIKES), "the other channels are kept"
        other = np.delete(np.arange(len(NAMES)), KNEE)
        assert np.isfinite(series.angles[list(SPIKES)][:, other][:, [NAMES[k] != "pelvis_rotation"
                                                                     for k in other]]).all()
        ex = AngleExtractor(TABLE, segments=SEGMENTS, rest=REST, filter=spec)
        frames = [ex.update(r, ti) for r, ti in zip(R, t, strict=True)]
        stream = np.array([f.angles for f in frames])
        np.testing.assert_allclose(stream, series.angles, atol=1e-7, equal_nan=True)
        flagged = [i for i, f in enumerate(frames) if f.implausible]
        assert flagged == list(SPIKES) and all(frames[i].implausible == (KNEE,) for i in SPIKES)


def test_the_spike_does_not_leak_into_the_filtered_neighbours() -> None:
    """Tested before the filter: the spike is a missing sample, bridged by interpolation; the
    neighbours are what they would be without it (within the interpolation's error)."""
    t, R, targets = squat_with_spikes()
    clean = np.array(targets["knee_angle_r"], dtype=np.float64)
    clean[list(SPIKES)] = np.interp(list(SPIKES), np.delete(np.arange(len(t)), SPIKES),
                                    np.delete(clean, SPIKES))
    targets_clean = dict(targets, knee_angle_r=clean)
    R_clean = pose_from_angles(TABLE, targets_clean, segments=SEGMENTS, rest=REST)
    got = extract_batch(TABLE, R, t, segments=SEGMENTS, rest=REST).angles[:, KNEE]
    want = extract_batch(TABLE, R_clean, t, segments=SEGMENTS, rest=REST).angles[:, KNEE]
    after = np.arange(93, 120)
    np.testing.assert_allclose(got[after], want[after], atol=0.05)
    np.testing.assert_allclose(got[:90], want[:90], atol=1e-9)  # causal: nothing before it changes


def test_filtered_overshoot_past_a_limit_is_blanked_too() -> None:
    """A step to just inside a limit overshoots it after the Butterworth (about 4 %): those
    outputs are blanked, so no output lies outside its range."""
    n = 120
    t = np.arange(n) / 60.0
    hip = np.where(t < 1.0, 0.0, 145.0)  # limit 150
    k = NAMES.index("hip_flexion_r")
    R = pose_from_angles(TABLE, {"hip_flexion_r": hip}, segments=SEGMENTS, rest=REST)
    series = extract_batch(TABLE, R, t, segments=SEGMENTS, rest=REST)
    raw = extract_batch(TABLE, R, t, segments=SEGMENTS, rest=REST, filter=FilterSpec(kind="none"))
    assert not raw.implausible.any(), "every input is plausible"
    out = series.angles[:, k]
    lo, hi = load_joint_limits().range("hip_flexion_r")
    assert series.implausible[:, k].any(), "the overshoot passes 150"
    assert np.nanmax(out) <= hi and np.nanmin(out) >= lo
    np.testing.assert_array_equal(np.isnan(out), series.implausible[:, k])
    assert np.nanmax(out) > 140 and np.isfinite(out[-10:]).all(), "the settled value is kept"
    ex = AngleExtractor(TABLE, segments=SEGMENTS, rest=REST)
    stream = np.array([ex.update(r, ti).angles[k] for r, ti in zip(R, t, strict=True)])
    np.testing.assert_array_equal(np.isnan(stream), np.isnan(out))


def test_channels_without_a_range_are_never_blanked_and_bounds_are_inclusive() -> None:
    x = np.array([[170.0, 500.0, -30.0], [170.0001, -500.0, -30.0001], [np.nan, 0.0, 0.0]])
    names = ["knee_angle_r", "knee_c1", "knee_angle_l"]
    y, bad = blank_implausible(x, names)
    np.testing.assert_array_equal(bad, [[False, False, False], [True, False, True], [False, False, False]])
    assert y[0, 0] == 170.0 and y[0, 2] == -30.0 and y[1, 1] == -500.0
    assert math.isnan(y[1, 0]) and math.isnan(y[1, 2]) and math.isnan(y[2, 0])
    with pytest.raises(ValueError, match="one column per name"):
        blank_implausible(x, names[:2])


def test_the_summary_counts_and_uses_only_plausible_samples() -> None:
    t, R, _ = squat_with_spikes()
    kept = extract_batch(TABLE, R, t, segments=SEGMENTS, rest=REST, filter=FilterSpec(kind="none"),
                         blank=False)  # as the live recorder stores its raw series
    assert kept.implausible_counts["knee_angle_r"] == len(SPIKES)
    assert np.nanmin(kept.angles[:, KNEE]) == pytest.approx(-60.0, abs=1e-6)
    summary = summarise(t, kept.angles, TABLE.channels, activity="squats")
    q = summary.quality
    assert q.implausible_samples["knee_angle_r"] == len(SPIKES) and q.implausible_total == len(SPIKES)
    assert set(q.implausible_samples) == set(NAMES)
    knee = next(c for c in summary.channels if c.name == "knee_angle_r")
    lo, hi = load_joint_limits().range("knee_angle_r")
    assert lo <= knee.min_deg and knee.max_deg <= hi and knee.min_deg > -10, "the spike is not in the ROM"
    assert knee.n_valid == len(t) - len(SPIKES)
    assert summary.repetitions is not None and summary.repetitions.count == 3
    blanked = extract_batch(TABLE, R, t, segments=SEGMENTS, rest=REST, filter=FilterSpec(kind="none"))
    again = summarise(t, blanked.angles, TABLE.channels, activity="squats")
    assert next(c for c in again.channels if c.name == "knee_angle_r") == knee, "the same figures"
    assert summary.to_dict()["quality"]["implausible_samples"]["knee_angle_r"] == len(SPIKES)


def test_blanked_values_are_empty_in_csv_and_nan_in_mot(tmp_path: Path) -> None:
    t, R, _ = squat_with_spikes()
    series = extract_batch(TABLE, R, t, segments=SEGMENTS, rest=REST)
    write_angles(tmp_path / "a.csv", series.t, series.angles, NAMES)
    write_angles(tmp_path / "a.mot", series.t, series.angles, NAMES)
    rows = (tmp_path / "a.csv").read_text().splitlines()
    for i in SPIKES:
        assert rows[1 + i].split(",")[1 + KNEE] == ""
    mot = read_mot(tmp_path / "a.mot")
    assert np.isnan(mot.column("knee_angle_r")[list(SPIKES)]).all()
    assert np.nanmin(mot.column("knee_angle_r")) >= -30.0
