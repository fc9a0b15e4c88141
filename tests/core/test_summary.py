"""Session summaries: zero-phase filtering, statistics, repetitions, gait, data quality, JSON."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy import signal

from core.analysis.gait import GaitSummary, analyse_gait, looks_like_walking, symmetry_index, walking_speed
from core.analysis.summary import activity_plan, summarise, zero_phase_filter
from core.extractor import extract_batch
from core.filters import FilterSpec, filter_series
from core.synthetic import pose_from_angles, squat_angles, walking_path
from tests.core import handmade

rng = np.random.default_rng(23)
FS = 60.0
UP = (0.0, -1.0, 0.0)


def bump(phase: np.ndarray, centre: float, width: float) -> np.ndarray:
    d = (phase - centre + 0.5) % 1.0 - 0.5
    return np.exp(-0.5 * (d / width) ** 2)


def knee_shape(phase: np.ndarray) -> np.ndarray:
    """A knee flexion pattern over the gait cycle (0 = contact): loading flexion at 15 %, swing
    peak at 72 %; scaled to 0..1."""
    def f(p: np.ndarray) -> np.ndarray:
        return 0.25 * bump(p, 0.15, 0.06) + bump(p, 0.72, 0.1)
    grid = f(np.linspace(0.0, 1.0, 10001))
    return (f(phase) - grid.min()) / np.ptp(grid)


def gait(t: np.ndarray, *, cadence: float = 110.0, knee_rom: tuple[float, float] = (60.0, 50.0),
         hip_rom: tuple[float, float] = (40.0, 40.0)) -> dict[str, np.ndarray]:
    """Knee and hip flexion of a walk at ``cadence`` steps/min, left half a stride after right."""
    stride = 120.0 / cadence
    out = {}
    for side, shift, k, h in (("r", 0.0, knee_rom[0], hip_rom[0]), ("l", 0.5, knee_rom[1], hip_rom[1])):
        phase = (t / stride + shift) % 1.0
        out[f"knee_angle_{side}"] = 3.0 + k * knee_shape(phase)
        out[f"hip_flexion_{side}"] = 10.0 + 0.5 * h * np.cos(2 * np.pi * phase)
    return out


def walk_root(t: np.ndarray, stride: float) -> np.ndarray:
    """1.2 m/s along z (up = -y), with lateral sway, vertical bob and 1 cm jitter."""
    sway = 0.03 * np.sin(2 * np.pi * t / stride)
    bob = -0.9 + 0.02 * np.sin(4 * np.pi * t / stride)
    return np.column_stack([sway, bob, 1.2 * t]) + rng.normal(0.0, 0.01, (len(t), 3))


def as_matrix(d: dict[str, np.ndarray]) -> tuple[list[str], np.ndarray]:
    return list(d), np.column_stack(list(d.values()))


# -- zero-phase filtering ---------------------------------------------------------------------


def test_zero_phase_equals_sosfiltfilt_on_a_uniform_series() -> None:
    t = np.arange(1200) / FS
    x = np.cumsum(rng.normal(size=(1200, 3)), axis=0)
    zp = zero_phase_filter(t, x)
    ref = signal.sosfiltfilt(signal.butter(2, 6.0, fs=FS, output="sos"), x, axis=0)
    np.testing.assert_allclose(zp.y, ref, atol=1e-9)
    assert zp.rate_hz == pytest.approx(FS) and zp.filtered_runs == 3 and zp.unfiltered_runs == 0
    assert not zp.clamped
    low = zero_phase_filter(np.arange(100) / 10.0, x[:100])  # 10 fps: 6 Hz is clamped to 4 Hz
    assert low.clamped and low.effective_cutoff_hz == pytest.approx(4.0)


def test_zero_phase_has_no_lag_unlike_the_causal_filter() -> None:
    t = np.arange(600) / FS
    x = (40.0 + 30.0 * np.sin(2 * np.pi * 1.0 * t))[:, None]
    peaks = signal.find_peaks(x[:, 0])[0]
    zero = signal.find_peaks(zero_phase_filter(t, x).y[:, 0])[0]
    live = signal.find_peaks(filter_series(FilterSpec(), t, x)[0][:, 0])[0]
    assert np.abs(zero - peaks).max() <= 1  # peak times kept within a frame
    assert (live[1:] - peaks[1:]).min() >= 2  # the causal filter lags


def test_short_gaps_are_bridged_long_ones_split_and_short_runs_left_raw() -> None:
    t = np.arange(900) / FS
    x = (40.0 + 30.0 * np.sin(2 * np.pi * 0.8 * t))[:, None]
    x_gaps = x.copy()
    x_gaps[300:310] = np.nan  # 0.17 s: bridged
    x_gaps[500:600] = np.nan  # 1.7 s: splits the run
    x_gaps[606:] = np.nan  # 6 samples, then nothing: too short to filter
    zp = zero_phase_filter(t, x_gaps)
    assert np.isnan(zp.y[300:310]).all() and np.isnan(zp.y[500:600]).all()
    assert (zp.filtered_runs, zp.unfiltered_runs, zp.unfiltered_samples) == (1, 1, 6)
    np.testing.assert_array_equal(zp.y[600:606], x[600:606])
    full = zero_phase_filter(t, x).y
    ok = np.isfinite(zp.y[:500, 0])
    # close to the filtered full series: the bridge is a chord, the run's end an edge
    np.testing.assert_allclose(zp.y[:500][ok], full[:500][ok], atol=0.02 * np.ptp(x))
    # missing frames (not just NaN ones) are bridged the same way, on a uniform grid
    keep = np.ones(len(t), dtype=bool)
    keep[300:310] = False
    dropped = zero_phase_filter(t[keep], x[keep])
    np.testing.assert_allclose(dropped.y[:, 0], full[keep, 0], atol=0.02 * np.ptp(x))


def test_bad_filter_input_is_refused() -> None:
    with pytest.raises(ValueError, match="expected t"):
        zero_phase_filter(np.zeros(5), np.zeros(5))
    with pytest.raises(ValueError, match="strictly increasing"):
        zero_phase_filter(np.array([0.0, 1.0, 1.0]), np.zeros((3, 1)))
    with pytest.raises(ValueError, match="cutoff_hz"):
        zero_phase_filter(np.arange(3.0), np.zeros((3, 1)), cutoff_hz=0.0)


# -- statistics and repetitions ---------------------------------------------------------------


def squat_session(reps: int = 6, depth: float = 1.0, noise: float = 1.0) -> tuple[np.ndarray, list[str],
                                                                                    np.ndarray]:
    t = np.arange(0.0, 2.5 * reps + 1.0, 1.0 / FS)
    target = squat_angles(t, reps=reps, duration_s=2.5 * reps, depth=depth)
    names, x = as_matrix({k: target[k] for k in ("hip_flexion_r", "hip_flexion_l", "knee_angle_r",
                                                  "knee_angle_l", "lumbar_extension")})
    return t, names, x + rng.normal(0.0, noise, x.shape)


def test_channel_statistics_match_numpy_on_the_filtered_series() -> None:
    t, names, x = squat_session()
    x[100:110, 2] = np.nan
    channels = [{"name": n, "label": n.replace("_", " "), "role": "clinical", "clinical": True}
                for n in names]
    channels[4]["role"], channels[4]["clinical"] = "informational", False
    s = summarise(t, x, channels)
    y = zero_phase_filter(t, x).y
    for k, st in enumerate(s.channels):
        v = y[:, k][np.isfinite(y[:, k])]
        assert st.n_valid == len(v) == len(t) - (10 if k == 2 else 0)
        assert st.min_deg == pytest.approx(v.min()) and st.max_deg == pytest.approx(v.max())
        assert st.mean_deg == pytest.approx(v.mean()) and st.sd_deg == pytest.approx(v.std(ddof=1))
        assert st.rom_deg == pytest.approx(np.ptp(v))
        assert (st.p5_deg, st.p95_deg) == pytest.approx(tuple(np.percentile(v, [5, 95])))
    assert s.channels[2].rom_deg == pytest.approx(90.0, abs=4.0)  # knee: max - min, noise included
    assert s.channels[4].role == "informational" and not s.channels[4].clinical
    assert s.channels[0].label == "hip flexion r" and s.channels[0].clinical


@pytest.mark.parametrize(("activity", "reps", "depth"), [("squat", 6, 1.0), ("Squats", 4, 0.6),
                                                         (None, 5, 0.8)])
def test_repetitions_are_found_with_their_rom(activity: str | None, reps: int, depth: float) -> None:
    t, names, x = squat_session(reps, depth, noise=0.7)
    x[int(3.6 * FS) : int(3.8 * FS)] = np.nan  # a short hole inside the second repetition
    s = summarise(t, x, names, activity=activity)
    assert s.analysed == "repetitions" and s.gait is None
    r = s.repetitions
    assert r is not None
    assert r.count == reps and len(r.events) == reps
    assert r.channels == ("knee_angle_r", "knee_angle_l") and r.direction == "flexion"
    for e in r.events:
        assert e.rom_deg == pytest.approx(90.0 * depth, abs=2.0)
    assert r.rom_mean_deg == pytest.approx(90.0 * depth, abs=2.0)
    assert r.duration_mean_s == pytest.approx(np.mean([e.duration_s for e in r.events]))


def test_sit_to_stand_is_counted_per_stand_up_and_hip_is_the_fallback() -> None:
    t = np.arange(0.0, 13.5, 1.0 / FS)
    s_ = squat_angles(t, reps=5, duration_s=12.5)
    names, x = as_matrix({"hip_flexion_r": 95.0 - s_["hip_flexion_r"] + 5.0})  # seated first
    s = summarise(t, x, names, activity="sit-to-stand")
    assert s.repetitions is not None and s.repetitions.count == 5
    assert s.repetitions.channels == ("hip_flexion_r",) and s.repetitions.direction == "extension"


def test_no_label_and_no_cycles_reports_neither() -> None:
    t = np.arange(0.0, 10.0, 1.0 / FS)
    names, x = as_matrix({"knee_angle_r": 5.0 + rng.normal(0, 1, len(t)), "knee_angle_l": 5.0 + 0 * t})
    s = summarise(t, x, names)
    assert s.analysed is None and s.repetitions is None and s.gait is None
    told = summarise(t, x, names, activity="squat")  # asked for: reported, even as zero
    assert told.repetitions is not None and told.repetitions.count == 0


def test_activity_labels() -> None:
    assert activity_plan("walking") == ("walking", "auto")
    assert activity_plan("Gait 10 m") == ("walking", "auto")
    assert activity_plan("squat") == ("repetitions", "flexion")
    assert activity_plan("sit_to_stand") == ("repetitions", "auto")
    assert activity_plan("5x STS") == ("repetitions", "auto")
    assert activity_plan("balance") == (None, "auto")
    assert activity_plan(None) == (None, "auto")


# -- gait -------------------------------------------------------------------------------------


def walking_session(duration: float = 29.8, cadence: float = 110.0) -> tuple[np.ndarray, list[str],
                                                                             np.ndarray, np.ndarray]:
    t = np.arange(0.0, duration, 1.0 / FS)
    names, x = as_matrix(gait(t, cadence=cadence))
    names.append("pelvis_tilt")
    x = np.column_stack([x, 5.0 * np.sin(4 * np.pi * t / (120.0 / cadence))])
    return t, names, x + rng.normal(0.0, 1.0, x.shape), walk_root(t, 120.0 / cadence)


def expected_steps(t: np.ndarray, cadence: float) -> int:
    """Swing peaks (72 % of each side's cycle) that the record holds with time to finish
    (the knee is back down about 0.2 s after the peak)."""
    stride = 120.0 / cadence
    n = 0
    for shift in (0.0, 0.5):
        peaks = (np.arange(-2, 60) + 0.72 - shift) * stride
        n += int(((peaks > 0.1) & (peaks < t[-1] - 0.25)).sum())
        assert not ((peaks > t[-1] - 0.35) & (peaks < t[-1] - 0.15)).any(), "choose a clearer duration"
    return n


@pytest.mark.parametrize("activity", ["walking", None])
def test_walking_cadence_steps_speed_and_symmetry(activity: str | None) -> None:
    t, names, x, root = walking_session()
    s = summarise(t, x, names, root=root, up=UP, activity=activity)
    assert s.analysed == "walking" and s.repetitions is None
    g = s.gait
    assert g is not None and g.right is not None and g.left is not None
    assert g.steps == expected_steps(t, 110.0)
    assert g.cadence_steps_per_min == pytest.approx(110.0, abs=1.0)
    assert g.stride_time_s == pytest.approx(120.0 / 110.0, abs=0.01)
    assert g.walking_speed_m_s == pytest.approx(1.2, abs=0.05)
    assert g.stride_length_m == pytest.approx(1.2 * 120.0 / 110.0, abs=0.06)
    assert g.right.knee_rom_deg == pytest.approx(60.0, abs=2.0)
    assert g.left.knee_rom_deg == pytest.approx(50.0, abs=2.0)
    assert g.knee_rom_symmetry_pct == pytest.approx(100.0 * 10.0 / 55.0, abs=1.5)
    assert g.hip_rom_symmetry_pct == pytest.approx(0.0, abs=1.5)
    assert g.left_right_phase == pytest.approx(0.5, abs=0.05)


def test_cycle_normalised_waveforms() -> None:
    t, names, x, _ = walking_session()
    g = summarise(t, x, names, activity="walking").gait
    assert g is not None and g.right is not None and g.left is not None
    assert set(g.right.waveforms) == {"knee_angle_r", "hip_flexion_r", "pelvis_tilt"}
    assert set(g.left.waveforms) == {"knee_angle_l", "hip_flexion_l", "pelvis_tilt"}
    wave = g.right.waveforms["knee_angle_r"]
    assert len(wave.mean) == len(wave.sd) == 101 and wave.cycles == g.right.cycles >= 25
    mean = np.array(wave.mean)
    # the cycle starts at the knee's extension at the end of swing: near the true contact
    truth = 3.0 + 60.0 * knee_shape(np.linspace(0.0, 1.0, 101))
    lag = np.argmax([np.corrcoef(np.roll(truth, k), mean)[0, 1] for k in range(-10, 11)]) - 10
    assert abs(lag) <= 3  # within 3 % of the cycle
    np.testing.assert_allclose(mean, np.roll(truth, lag), atol=4.0)
    assert 40 <= int(np.argmax(mean)) + lag <= 100 and max(wave.sd) < 3.0  # tight, repeatable cycles


def test_gait_pieces() -> None:
    assert symmetry_index(60.0, 50.0) == pytest.approx(18.1818, abs=1e-3)
    assert symmetry_index(50.0, 50.0) == 0.0 and math.isnan(symmetry_index(0.0, 0.0))
    t = np.arange(0.0, 10.0, 0.1)
    line = np.column_stack([1.5 * t, 0.3 * np.sin(t), 0.0 * t])  # up = y: its bob does not count
    assert walking_speed(t, line, up=(0, 1, 0)) == pytest.approx(1.5)
    holes = line.copy()
    holes[40:70] = np.nan  # 3 s missing: neither distance nor time counts
    assert walking_speed(t, holes, up=(0, 1, 0)) == pytest.approx(1.5)
    # squats: both knees flex together, which is not walking
    ts = np.arange(0.0, 16.0, 1.0 / FS)
    sq = squat_angles(ts, reps=6, duration_s=15.0)
    names, x = as_matrix({k: sq[k] for k in ("knee_angle_r", "knee_angle_l")})
    found = analyse_gait(ts, x, names)
    assert isinstance(found, GaitSummary) and not looks_like_walking(found)
    one_side = analyse_gait(ts, x[:, :1], names[:1])
    assert one_side.left is None and math.isnan(one_side.knee_rom_symmetry_pct)


def test_end_to_end_walk_through_the_extractor() -> None:
    table = handmade.table(up=list(UP))
    t = np.arange(0.0, 20.0, 1.0 / 30.0)  # a 30 fps camera
    root, heading = walking_path(t, speed=1.2, up=UP, forward=(0, 0, 1))
    R = pose_from_angles(table, gait(t), segments=handmade.SEGMENTS, heading_deg=heading)
    series = extract_batch(table, R, t, segments=handmade.SEGMENTS, root=root)
    s = summarise(series.t, series.angles, series.channels, valid=series.valid, root=root, up=UP)
    assert s.analysed == "walking" and s.gait is not None
    assert s.gait.cadence_steps_per_min == pytest.approx(110.0, abs=1.5)
    assert s.gait.walking_speed_m_s == pytest.approx(1.2, abs=0.05)
    assert s.gait.knee_rom_symmetry_pct == pytest.approx(100.0 * 10.0 / 55.0, abs=2.0)
    roles = {c.name: c.role for c in s.channels}
    assert roles["pelvis_rotation"] == "informational" and roles["knee_angle_r"] == "clinical"


# -- data quality and JSON ------------------------------------------------------------------


def test_data_quality_numbers() -> None:
    t, names, x = squat_session(4)
    keep = np.ones(len(t), dtype=bool)
    keep[200:212] = False  # 12 frames never arrived
    t, x = t[keep], x[keep]
    valid = np.ones(len(t), dtype=bool)
    valid[400:430] = False  # 30 frames rejected by the extractor
    t_bad = t.copy()
    t_bad[500] = t_bad[499]  # one frame out of order: set aside, which leaves a second hole
    latency = rng.gamma(4.0, 10.0, len(t))
    s = summarise(t_bad, x, names, valid=valid, latency_ms=latency, dropped_frames=7)
    q = s.quality
    assert q.frames == len(t) and q.out_of_order_frames == 1
    assert q.valid_frames == len(t) - 31 and q.valid_fraction == pytest.approx((len(t) - 31) / len(t))
    assert q.dropped_frames == 7
    assert q.time_gaps == 2 and q.missing_frames == 13
    assert q.rate_hz == pytest.approx(FS) and q.duration_s == pytest.approx(t[-1] - t[0])
    assert q.latency_p50_ms == pytest.approx(np.percentile(latency, 50))
    assert q.latency_p99_ms == pytest.approx(np.percentile(latency, 99))
    assert q.latency_samples == len(t)
    assert all(st.n_valid == len(t) - 31 for st in s.channels)
    assert s.filter.order == 2 and s.filter.effective_order == 4 and s.filter.zero_phase
    no_latency = summarise(t, x, names).quality
    assert math.isnan(no_latency.latency_p50_ms) and no_latency.latency_samples == 0


def test_to_dict_is_plain_json_without_nan() -> None:
    t, names, x, root = walking_session(12.0)
    names.append("pelvis_rotation")
    x = np.column_stack([x, np.full(len(t), np.nan)])  # a channel that is never defined
    s = summarise(t, x, names, root=root, up=UP, activity="walking", latency_ms=[30.0, 40.0])
    d = s.to_dict()
    text = json.dumps(d, allow_nan=False)
    assert json.loads(text) == d
    assert d["channels"][-1]["mean_deg"] is None and d["channels"][-1]["n_valid"] == 0
    assert d["gait"]["right"]["waveforms"]["knee_angle_r"]["cycles"] >= 5
    ts, ns, xs = squat_session(3)
    reps = summarise(ts, xs, ns, activity="squat")
    r = json.loads(json.dumps(reps.to_dict(), allow_nan=False))
    assert r["repetitions"]["count"] == 3 and set(r["repetitions"]["events"][0]) == {
        "index", "t_start", "t_peak", "t_end", "peak_deg", "rom_deg", "start_deg"}
    empty = summarise(np.zeros(0), np.zeros((0, 2)), ["knee_angle_r", "knee_angle_l"])
    json.dumps(empty.to_dict(), allow_nan=False)
    assert empty.quality.frames == 0


def test_bad_shapes_are_refused() -> None:
    t = np.arange(10.0)
    with pytest.raises(ValueError, match="one column per channel"):
        summarise(t, np.zeros((10, 3)), ["a", "b"])
    with pytest.raises(ValueError, match="valid"):
        summarise(t, np.zeros((10, 2)), ["a", "b"], valid=np.ones(9, dtype=bool))
    with pytest.raises(ValueError, match="root"):
        summarise(t, np.zeros((10, 2)), ["a", "b"], root=np.zeros((10, 2)))
