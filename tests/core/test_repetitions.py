"""The causal repetition counter: known squats, noise and gaps, direction, streaming = batch."""

from __future__ import annotations

import math

import numpy as np
import pytest

from core.analysis.repetitions import (
    RepetitionCounter,
    RepetitionSpec,
    RepState,
    count_repetitions,
    flexion_channels,
    flexion_signal,
)
from core.filters import FilterSpec, filter_series
from core.synthetic import squat_angles

rng = np.random.default_rng(5)
FS = 30.0


def knee(reps: int, duration_s: float, depth: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(0.0, duration_s + 1.0, 1.0 / FS)  # one second standing at the end
    return t, squat_angles(t, reps=reps, duration_s=duration_s, depth=depth)["knee_angle_r"]


def causal(t: np.ndarray, x: np.ndarray) -> np.ndarray:
    return filter_series(FilterSpec(), t, x[:, None])[0][:, 0]


@pytest.mark.parametrize(("reps", "depth"), [(1, 1.0), (3, 0.5), (8, 1.0), (12, 0.3)])
def test_known_squats_are_counted_with_their_depth(reps: int, depth: float) -> None:
    duration = 2.5 * reps
    t, x = knee(reps, duration, depth)
    events = count_repetitions(t, x)
    assert len(events) == reps
    assert [e.index for e in events] == list(range(1, reps + 1))
    for i, e in enumerate(events):
        assert e.rom_deg == pytest.approx(90.0 * depth, abs=2.0)
        assert e.start_deg == pytest.approx(5.0, abs=0.5)
        assert e.t_peak == pytest.approx((i + 0.5) * 2.5, abs=1.0 / FS)  # bottom of the squat
        assert e.t_start <= e.t_peak <= e.t_end <= (i + 1) * 2.5
        assert e.duration_s > 1.0


def test_noise_and_a_short_gap_change_neither_count_nor_depth() -> None:
    t, x = knee(6, 15.0)
    gap = slice(int(6.1 * FS), int(6.3 * FS))  # 0.2 s missing, inside the third repetition
    noisy = x + rng.normal(0.0, 0.5, len(x))
    noisy[gap] = np.nan
    events = count_repetitions(t, causal(t, noisy))  # as live: after the causal filter
    assert len(events) == 6
    for e in events:  # ROM is max - min, so noise widens it: 0.5 degrees raw stays within 2
        assert e.rom_deg == pytest.approx(90.0, abs=2.0)
    rough = x + rng.normal(0.0, 2.0, len(x))
    rough[gap] = np.nan
    assert len(count_repetitions(t, rough)) == 6  # raw, rough: the count still holds


def test_a_long_gap_abandons_the_repetition_in_progress() -> None:
    t, x = knee(5, 12.5)
    x = x.copy()
    gap = (t > 6.0) & (t < 7.0)  # one second missing around the bottom of the third
    x[gap] = np.nan
    events = count_repetitions(t, x)
    assert len(events) == 4
    assert not any(e.t_start < 6.5 < e.t_end for e in events)
    assert [e.index for e in events] == [1, 2, 3, 4]


def test_streaming_equals_batch_and_states_go_round() -> None:
    t, x = knee(4, 10.0)
    x = causal(t, x + rng.normal(0.0, 1.0, len(x)))
    counter = RepetitionCounter()
    assert counter.state is RepState.IDLE and counter.count == 0
    streamed, states = [], []
    for ti, xi in zip(t.tolist(), x.tolist(), strict=True):
        event = counter.update(ti, xi)
        if event is not None:
            streamed.append(event)
            assert counter.count == event.index
        if not states or states[-1] is not counter.state:
            states.append(counter.state)
    assert streamed == count_repetitions(t, x)
    cycle = [RepState.IDLE, RepState.OUTWARD, RepState.RETURNING]
    assert states == cycle * 4 + [RepState.IDLE]
    assert counter.range_estimate_deg == pytest.approx(90.0, abs=2.0)
    counter.reset()
    assert counter.count == 0 and math.isnan(counter.range_estimate_deg)


def test_small_fast_or_unreturned_movements_are_not_repetitions() -> None:
    t = np.arange(0.0, 20.0, 1.0 / FS)
    assert count_repetitions(t, 10.0 + 7.5 * np.sin(2 * np.pi * 0.4 * t)) == []  # 15 degrees
    jerks = 5.0 + 40.0 * (np.sin(2 * np.pi * 2.5 * t) > 0.5)  # 40 degrees for 0.13 s each
    assert count_repetitions(t, jerks) == []
    hold = np.interp(t, [0, 2, 20], [5, 95, 95])  # down and never back up
    assert count_repetitions(t, hold) == []


def test_a_bounce_at_the_bottom_is_one_repetition() -> None:
    t = np.arange(0.0, 6.0, 1.0 / FS)
    x = np.interp(t, [0, 0.5, 1.5, 2.0, 2.5, 3.5, 6.0], [5, 5, 95, 75, 95, 5, 5])
    events = count_repetitions(t, x)
    assert len(events) == 1
    assert events[0].peak_deg == pytest.approx(95.0)
    assert events[0].rom_deg == pytest.approx(90.0)


def test_sit_to_stand_is_counted_from_the_starting_posture_in_auto() -> None:
    t, x = knee(5, 12.5)
    seated = 95.0 - x + 5.0  # knee 95 seated, 5 standing: five stand-ups, back to sitting
    auto = count_repetitions(t, seated, RepetitionSpec(direction="auto"))
    assert len(auto) == 5
    assert all(e.peak_deg < e.start_deg for e in auto)  # an extension excursion
    assert auto[0].rom_deg == pytest.approx(90.0, abs=2.0)
    counter = RepetitionCounter(RepetitionSpec(direction="auto"))
    assert counter.direction is None
    for ti, xi in zip(t.tolist(), seated.tolist(), strict=True):
        counter.update(ti, xi)
    assert counter.direction == "extension"
    # counted as flexion cycles instead, the first stand-up is no repetition
    assert len(count_repetitions(t, seated, RepetitionSpec(direction="flexion"))) == 4
    assert len(count_repetitions(t, seated, RepetitionSpec(direction="extension"))) == 5
    assert len(count_repetitions(t, x, RepetitionSpec(direction="auto"))) == 5  # squats too


def test_bad_samples_are_ignored_not_raised() -> None:
    t, x = knee(3, 7.5)
    counter = RepetitionCounter()
    events = []
    for ti, xi in zip(t.tolist(), x.tolist(), strict=True):
        for bad_t, bad_x in ((math.nan, xi), (ti - 1.0, xi), (ti, math.inf)):
            assert counter.update(bad_t, bad_x) is None
        event = counter.update(ti + 1e-6, xi)
        if event is not None:
            events.append(event)
    assert len(events) == 3


def test_default_signal_is_knee_flexion_else_hip() -> None:
    names = ["hip_flexion_r", "hip_flexion_l", "knee_angle_r", "knee_angle_l", "ankle_angle_r"]
    assert flexion_channels(names) == (2, 3)
    assert flexion_channels(["knee_angle_l", "hip_flexion_r"]) == (0,)
    assert flexion_channels(["hip_flexion_l", "lumbar_extension", "hip_flexion_r"]) == (2, 0)
    assert flexion_channels(["lumbar_extension"]) == ()
    a = np.array([[0.0, 0.0, 40.0, 60.0, 0.0], [0.0, 0.0, np.nan, 60.0, 0.0],
                  [0.0, 0.0, np.nan, np.nan, 0.0]])
    np.testing.assert_array_equal(flexion_signal(a, (2, 3)), [50.0, 60.0, np.nan])
    assert flexion_signal(a[0], (2, 3)) == 50.0  # one frame
    assert np.isnan(flexion_signal(a, ())).all()


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"min_amplitude_deg": 0.0}, "min_amplitude_deg"),
    ({"hysteresis": 1.0}, "hysteresis"),
    ({"return_fraction": 0.0}, "return_fraction"),
    ({"min_duration_s": -1.0}, "min_duration_s"),
    ({"max_gap_s": math.nan}, "max_gap_s"),
    ({"direction": "up"}, "direction"),
    ({"range_memory": 0}, "range_memory"),
])
def test_bad_settings_are_refused(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        RepetitionSpec(**kwargs)


def test_series_of_the_wrong_shape_is_refused() -> None:
    with pytest.raises(ValueError, match="expected t"):
        count_repetitions(np.zeros(5), np.zeros(4))
