"""Branch tracking (core.unwrap): the batch path gives exactly the streaming path's numbers, a
glitch never leaves a row a turn away, a smooth half-turn stays continuous."""

from __future__ import annotations

import math

import numpy as np

from core.rotations import AxisDecomposition, Components, matrix_from_rotvec
from core.unwrap import Bounds, BranchTracker, YawTracker, branch_series, solve_branches, yaw_series

X, Y, Z = [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]


def components(rotvec_deg: np.ndarray) -> Components:
    """Swing-twist about y (swing projected on x, z) of rotations ``[T, N, 3]`` (degrees)."""
    n = rotvec_deg.shape[1]
    kernel = AxisDecomposition([Y] * n, [X] * n, [Z] * n, degrees=True)
    return kernel(matrix_from_rotvec(np.radians(rotvec_deg)))


def bounds(lo: list[float], hi: list[float], twist_offset: list[float] | None = None) -> Bounds:
    """One channel per component for each row: twist (+ offset), proj1, proj2, in the row's range."""
    n = len(lo)
    offset = np.zeros((n, 3))
    offset[:, 0] = twist_offset or 0.0
    return Bounds(row=np.repeat(np.arange(n), 3), w=np.tile(np.eye(3), (n, 1)),
                  offset=offset.ravel(), lo=np.repeat(lo, 3), hi=np.repeat(hi, 3), n_rows=n)


def stream(t: np.ndarray, c: Components, b: Bounds, max_gap_s: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    tracker = BranchTracker(max_gap_s, b)
    out = [tracker.update(float(ti), Components(c.twist[i], c.swing[i], c.proj[i], c.angle[i]))
           for i, ti in enumerate(t)]
    return np.array([o[0] for o in out]), np.array([o[1] for o in out])


def wandering(T: int, seed: int) -> tuple[np.ndarray, Components]:
    """Three rows whose rotation vectors wander through several turns, with glitch frames
    (a half-turn flip) and gaps."""
    r = np.random.default_rng(seed)
    steps = r.normal(scale=6.0, size=(T, 3, 3)) + np.array([0.0, 2.0, 0.0])  # drifts about y
    rv = np.cumsum(steps, axis=0)
    glitch = r.random((T, 3)) < 0.03
    rv[glitch] += r.choice([-1.0, 1.0], size=(int(glitch.sum()), 1)) * np.array([0.0, 185.0, 0.0])
    t = np.cumsum(r.uniform(0.01, 0.03, T))
    t[T // 3:] += 1.0
    return t, components(rv)


def test_batch_equals_streaming_bit_for_bit_on_a_trace_that_wanders_several_turns() -> None:
    for seed in range(3):
        t, c = wandering(4000, seed)
        # row 1's twist channel (twist - 150) stays in range for continued twists up to 330
        b = bounds([-170.0, -180.0, -30.0], [170.0, 180.0, 170.0], [0.0, -150.0, 0.0])
        twist_s, proj_s = stream(t, c, b)
        twist_b, proj_b = branch_series(t, c, b, 0.5)
        assert np.array_equal(twist_b, twist_s) and np.array_equal(proj_b, proj_s)
        # the same rotation as the principal value; off the principal branch, always within range
        assert np.allclose(np.mod(twist_b - c.twist + 180.0, 360.0), 180.0, atol=1e-6)
        off = ((twist_b != c.twist) | (proj_b != c.proj).any(axis=-1))[..., None]  # per row
        theta = np.concatenate([twist_b[..., None], proj_b], axis=-1) + b.offset.reshape(3, 3)
        assert np.all(~off | ((theta >= b.lo.reshape(3, 3)) & (theta <= b.hi.reshape(3, 3))))
        assert off[:, 1].mean() > 0.1, "row 1 runs off the principal branch, in range, for a while"
        assert np.all(np.abs(theta[off[..., 0]]) <= 180.0)
        # unbounded, the same trace ends turns away: the limits are what brings it back
        free, _ = branch_series(t, c, bounds([-math.inf] * 3, [math.inf] * 3), 0.5)
        assert np.abs(free).max() > 360.0


def test_a_glitch_does_not_leave_the_angle_a_turn_away() -> None:
    # twist about y: steady 10, a flip to -175 (a jump of 185: taken as continuing to 185), a
    # smooth drift to -100 (continued: 260), then back to 10 in one frame (continued: 370)
    twist = np.concatenate([np.full(10, 10.0), np.linspace(-175.0, -100.0, 16), np.full(30, 10.0)])
    rv = np.zeros((len(twist), 1, 3))
    rv[:, 0, 1] = twist
    c = components(rv)
    t = np.arange(len(twist)) / 30
    free, _ = branch_series(t, c, bounds([-math.inf], [math.inf]), 0.5)
    assert abs(free[-1, 0] - 370.0) < 1e-9  # without limits: a turn away until the next restart
    knee = bounds([-30.0], [170.0])
    got, _ = branch_series(t, c, knee, 0.5)
    np.testing.assert_allclose(got[:, 0], twist, atol=1e-9)  # re-anchored at the flip: principal
    assert np.array_equal(stream(t, c, knee)[0], got)


def test_a_smooth_swing_through_a_half_turn_stays_continuous() -> None:
    a = np.linspace(0.0, 250.0, 251)
    rv = np.zeros((len(a), 1, 3))
    rv[:, 0, 0] = a  # swing about x: proj1 = a, through 180
    c = components(rv)
    t = np.arange(len(a)) / 100
    wide = Bounds(row=np.zeros(1, dtype=np.intp), w=np.array([[0.0, 1.0, 0.0]]), offset=np.array([-80.0]),
                  lo=np.array([-90.0]), hi=np.array([180.0]), n_rows=1)  # theta = proj1 - 80
    _, proj = branch_series(t, c, wide, 0.5)
    np.testing.assert_allclose(proj[:, 0, 0], a, atol=1e-9)
    np.testing.assert_allclose(stream(t, c, wide)[1][:, 0, 0], a, atol=0)


def reference(d: np.ndarray, sigma: np.ndarray, b: np.ndarray, restart: np.ndarray, bad) -> tuple:
    """The rule frame by frame, as the streaming path applies it."""
    k = m = 0.0
    ks, ms = [], []
    for i in range(len(d)):
        if restart[i]:
            k = m = 0.0
        else:
            k, m = k + d[i], sigma[i] * m + b[i]
            if (k != 0 or m != 0) and bad(i, k, m):
                k = m = 0.0
        ks.append(k)
        ms.append(m)
    return np.array(ks), np.array(ms)


def test_the_batch_solver_follows_the_frame_by_frame_rule() -> None:
    r = np.random.default_rng(11)
    T = 6000
    for density in (0.002, 0.05, 0.3):
        d = np.where(r.random(T) < density, r.choice([-1.0, 1.0], T), 0.0)
        b = np.where(r.random(T) < density, r.choice([-1.0, 1.0], T), 0.0)
        sigma = np.where(r.random(T) < density, -1.0, 1.0)
        restart = r.random(T) < 0.001
        restart[0] = True
        limit = r.integers(1, 4, T)  # frame i re-anchors when |k| + |m| >= limit[i]

        def violated(frames: np.ndarray, k: np.ndarray, m: np.ndarray,
                     limit: np.ndarray = limit) -> np.ndarray:
            return np.abs(k) + np.abs(m) >= limit[frames]

        k, m = solve_branches(d, sigma, b, restart, violated)
        k_ref, m_ref = reference(d, sigma, b, restart, lambda i, k, m, lim=limit: abs(k) + abs(m) >= lim[i])
        assert np.array_equal(k, k_ref) and np.array_equal(m, m_ref), density


def test_yaw_batch_equals_streaming_and_stays_in_range() -> None:
    r = np.random.default_rng(5)
    T = 3000
    yaw = np.cumsum(r.normal(scale=20.0, size=T))
    yaw = 180.0 - np.mod(180.0 - yaw, 360.0)
    yaw[r.random(T) < 0.02] = np.nan
    t = np.cumsum(r.uniform(0.01, 0.05, T))
    t[2000:] += 1.0
    for lo, hi in ((-180.0, 180.0), (-60.0, 60.0)):
        tracker = YawTracker(0.5, -1.0, 3.0, (lo, hi))
        s = np.array([tracker.update(float(ti), float(y)) for ti, y in zip(t, yaw, strict=True)])
        batch = yaw_series(t, yaw, 0.5, -1.0, 3.0, (lo, hi))
        assert np.array_equal(np.isnan(batch), np.isnan(yaw))
        assert np.array_equal(batch[~np.isnan(batch)], s[~np.isnan(s)])
        principal = -yaw + 3.0
        off = np.abs(batch - principal) > 1e-9
        assert np.all(~off | ((batch >= lo) & (batch <= hi)))
