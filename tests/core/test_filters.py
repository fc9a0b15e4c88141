"""Causal filters: equality with scipy, gaps, rate tracking and clamping, One Euro."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal

from core.filters import FilterSpec, RateTracker, filter_series, make_filter

rng = np.random.default_rng(11)


def run(spec: FilterSpec, t: np.ndarray, x: np.ndarray) -> np.ndarray:
    f = make_filter(spec, x.shape[1])
    return np.vstack([f.update(float(ti), xi) for ti, xi in zip(t, x, strict=True)])


@pytest.mark.parametrize(("fs", "order"), [(60.0, 2), (30.0, 2), (100.0, 4), (25.0, 3)])
def test_streaming_equals_sosfilt(fs: float, order: int) -> None:
    t = np.arange(900) / fs
    x = np.cumsum(rng.normal(size=(900, 4)), axis=0)
    spec = FilterSpec(order=order)
    y = run(spec, t, x)
    sos = signal.butter(order, 6.0, fs=fs, output="sos")
    ref, _ = signal.sosfilt(sos, x, axis=0, zi=signal.sosfilt_zi(sos)[:, :, None] * x[0])
    np.testing.assert_allclose(y[1:], ref[1:], atol=1e-9, rtol=0)
    np.testing.assert_array_equal(y[0], x[0])  # the first sample starts at steady state


def test_batch_equals_streaming_with_nan_channels_and_gaps() -> None:
    t = np.cumsum(rng.uniform(0.9 / 60, 1.1 / 60, 1500))
    t[500:] += 0.08
    t[1000:] += 1.0
    x = np.cumsum(rng.normal(size=(1500, 3)), axis=0)
    x[100:105] = np.nan
    x[700:900, 1] = np.nan
    x[1200, 2] = np.nan
    for spec in (FilterSpec(), FilterSpec(kind="one_euro"), FilterSpec(kind="none")):
        y, info = filter_series(spec, t, x)
        np.testing.assert_allclose(y, run(spec, t, x), atol=1e-9, rtol=0)
        streaming = make_filter(spec, x.shape[1])
        for ti, xi in zip(t, x, strict=True):
            streaming.update(float(ti), xi)
        assert info == streaming.info()  # the same rate plan, so the same metadata


def gap_signal() -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(600) / 60
    x = (40 + 30 * np.sin(2 * np.pi * 0.8 * t))[:, None]
    return t, x


def test_short_gap_is_bridged_without_a_spike() -> None:
    t, x = gap_signal()
    full = run(FilterSpec(), t, x)
    keep = np.ones(len(t), dtype=bool)
    keep[300:310] = False  # 10 frames (0.17 s) missing
    y = run(FilterSpec(), t[keep], x[keep])
    rng_x = np.ptp(x)
    assert np.abs(y - x[keep]).max() < 0.1 * rng_x
    # close to what the filter would have given with nothing missing
    np.testing.assert_allclose(y[300:], full[keep][300:], atol=0.02 * rng_x)


def test_rejected_frames_are_bridged_like_missing_ones() -> None:
    t, x = gap_signal()
    xr = x.copy()
    xr[300:310] = np.nan
    y = run(FilterSpec(), t, xr)
    assert np.isnan(y[300:310]).all()
    assert np.abs(y[310:] - x[310:]).max() < 0.1 * np.ptp(x)


def test_long_gap_restarts_on_the_new_value() -> None:
    t, x = gap_signal()
    keep = np.ones(len(t), dtype=bool)
    keep[200:260] = False  # one second missing
    y = run(FilterSpec(), t[keep], x[keep])
    assert y[200, 0] == x[keep][200, 0]  # output = input on the first sample after the gap
    assert np.abs(y - x[keep]).max() < 0.1 * np.ptp(x)
    # what a filter that just carried on would do: it rings toward the stale state
    sos = signal.butter(2, 6.0, fs=60, output="sos")
    naive, _ = signal.sosfilt(sos, x[keep], axis=0, zi=signal.sosfilt_zi(sos)[:, :, None] * 0)
    assert np.abs(naive - x[keep]).max() > 0.5 * np.ptp(x)


def test_low_rate_clamps_the_cutoff_and_says_so() -> None:
    t = np.arange(100) / 10.0  # 10 fps: 6 Hz is above 0.4 x 10 Hz
    f = make_filter(FilterSpec(), 1)
    for ti in t:
        f.update(float(ti), np.array([1.0]))
    info = f.info()
    assert info.clamped and info.effective_cutoff_hz == pytest.approx(4.0)
    assert "clamped" in info.note and info.design_rate_hz == pytest.approx(10.0)
    f60 = make_filter(FilterSpec(), 1)
    for ti in np.arange(100) / 60:
        f60.update(float(ti), np.array([1.0]))
    assert not f60.info().clamped and f60.info().effective_cutoff_hz == 6.0


def test_jitter_does_not_redesign_but_a_new_rate_does() -> None:
    tracker = RateTracker()
    t = np.cumsum(rng.uniform(0.8 / 30, 1.2 / 30, 600))
    changes = [tracker.observe(float(ti))[1] for ti in t]
    assert sum(changes[32:]) == 0  # once the 31-interval window is full, jitter is absorbed
    assert tracker.design == pytest.approx(1 / 30, rel=0.1)
    t2 = t[-1] + np.cumsum(np.full(200, 1 / 15))
    changes = sum(tracker.observe(float(ti))[1] for ti in t2)
    assert changes >= 1 and tracker.design == pytest.approx(1 / 15, rel=0.1)


def test_redesign_keeps_the_output_continuous() -> None:
    t = np.concatenate([np.arange(300) / 60, 5 + np.arange(1, 200) / 15])
    x = (10 * np.sin(t))[:, None]
    y = run(FilterSpec(), t, x)
    assert np.abs(np.diff(y[:, 0])).max() < 1.0  # no step where the design changed


def test_one_euro_with_zero_beta_is_a_first_order_lowpass() -> None:
    spec = FilterSpec(kind="one_euro", min_cutoff_hz=2.0, beta=0.0)
    t = np.arange(300) / 50
    x = rng.normal(size=(300, 1))
    y = run(spec, t, x)
    tau, dt = 1 / (2 * np.pi * 2.0), 1 / 50
    alpha = 1 / (1 + tau / dt)
    ref, _ = signal.lfilter([alpha], [1, alpha - 1], x[1:, 0], zi=[(1 - alpha) * x[0, 0]])
    np.testing.assert_allclose(y[1:, 0], ref, atol=1e-12)


def test_one_euro_lags_less_on_fast_motion() -> None:
    t = np.arange(200) / 30
    x = (np.clip(t - 2, 0, None) * 120)[:, None]  # starts moving at 120 deg/s
    slow = run(FilterSpec(kind="one_euro", beta=0.0), t, x)
    fast = run(FilterSpec(kind="one_euro", beta=0.05), t, x)
    assert np.abs(fast - x)[100:].max() < 0.5 * np.abs(slow - x)[100:].max()


def test_no_filter_passes_through() -> None:
    t = np.arange(10) / 30
    x = rng.normal(size=(10, 2))
    np.testing.assert_array_equal(run(FilterSpec(kind="none"), t, x), x)


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"kind": "kalman"}, "filter kind: expected butterworth, one_euro or none"),
    ({"cutoff_hz": -1.0}, "filter cutoff_hz: expected a positive number"),
    ({"cutoff_hz": float("nan")}, "filter cutoff_hz: expected a positive number"),
    ({"order": 0}, "filter order: expected 1..8"),
    ({"max_cutoff_fraction": 0.6}, r"filter max_cutoff_fraction: expected in \(0, 0.5\)"),
    ({"rate_window": 30}, "filter rate_window: expected an odd count"),
    ({"beta": -1.0}, "filter beta: expected >= 0"),
])
def test_bad_filter_settings_are_named(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        FilterSpec(**kwargs)


def test_vectorised_rate_plan_equals_the_tracker() -> None:
    from core.filters import _rate_plan

    for n in (1, 5, 31, 32, 33, 4000):
        t = np.cumsum(rng.uniform(0.8 / 30, 1.2 / 30, n))
        if n > 1000:
            t[n // 2:] = t[n // 2] + np.cumsum(np.full(n - n // 2, 1 / 12))
        spec = FilterSpec()
        tracker = RateTracker(spec.rate_window, spec.redesign_tolerance)
        steps = [tracker.observe(float(ti)) for ti in t]
        periods, changed = _rate_plan(spec, t)
        np.testing.assert_array_equal(periods, [np.nan if p is None else p for p, _ in steps])
        np.testing.assert_array_equal(changed, [c for _, c in steps])


def test_one_euro_matches_the_reference_recursion() -> None:
    """Casiez et al.'s algorithm written out for one channel, against the streaming filter."""
    spec = FilterSpec(kind="one_euro", min_cutoff_hz=1.5, beta=0.05, d_cutoff_hz=1.0)
    t = np.cumsum(rng.uniform(0.02, 0.04, 400))
    x = np.cumsum(rng.normal(size=400)) * 3

    def alpha(cutoff: float, dt: float) -> float:
        return 1.0 / (1.0 + 1.0 / (2 * np.pi * cutoff * dt))

    ref, x_hat, dx_hat = [x[0]], x[0], 0.0
    for i in range(1, 400):
        dt = t[i] - t[i - 1]
        dx_hat = dx_hat + alpha(spec.d_cutoff_hz, dt) * ((x[i] - x_hat) / dt - dx_hat)
        x_hat = x_hat + alpha(spec.min_cutoff_hz + spec.beta * abs(dx_hat), dt) * (x[i] - x_hat)
        ref.append(x_hat)
    np.testing.assert_allclose(run(spec, t, x[:, None])[:, 0], ref, atol=1e-9)
