"""Ground contact in the offline fit (``core.bodyfit.contact``; docs/bodyfit.md).

The synthetic takes of test_bodyfit.py do not stand on a floor (their pelvis is held still, so
the squat lifts the feet by 36 cm, and the walk's feet slide), so contact is no model of them.
Here the same motions stand on one: the root is moved so that the standing foot (the lower
heel; both in the squat) stays where it was put down, and a standing foot's ankle is turned so
that it is flat on the floor (the ankles are not scored). Same camera, noise and depth biases.
"""

from __future__ import annotations

import math
from functools import cache

import numpy as np
import pytest

from core.bodyfit import fit_sequence, observation
from core.bodyfit.contact import (
    FOOT_MARKERS,
    ContactSettings,
    Spot,
    balance_up,
    contact_frames,
    contact_targets,
    fit_floor,
)
from core.bodyfit.kinematics import Kinematics, rotvec_to_matrix
from core.bodyfit.skeleton import CAM_FROM_REST, MARKERS
from core.bodyfit.solver import Camera
from tests.core.fit_checks import angle_mae
from tests.core.test_bodyfit import (
    _CH,
    CHANNELS,
    DOFS,
    FPS,
    LEGS,
    SECONDS,
    SEEDS,
    TRUE_SHAPE,
    H,
    W,
    _angles_through_table,
    _bone_bias,
    _visibility,
    squat,
    walk,
)

UP = np.array([0.0, -1.0, 0.0])  # the synthetic camera is level: up is its -y
_ANKLE = (_CH.index("ankle_angle_r"), _CH.index("ankle_angle_l"))
_HEELS = (FOOT_MARKERS[0][0], FOOT_MARKERS[1][0])


def _flat(kin: Kinematics, R_root: np.ndarray, q: np.ndarray, foot: int) -> np.ndarray:
    """``q`` with ``foot``'s ankle turned so its heel-toe line is level (secant steps)."""
    heel, toe = FOOT_MARKERS[foot]

    def slope(a: float) -> float:
        qq = q.copy()
        qq[_ANKLE[foot]] = a
        X = kin.pose(R_root, np.zeros(3), qq).markers
        d = X[toe] - X[heel]
        return float(d[1] / np.linalg.norm(d))

    a0, a1 = float(q[_ANKLE[foot]]), float(q[_ANKLE[foot]]) + 0.05
    g0, g1 = slope(a0), slope(a1)
    for _ in range(20):
        if abs(g1) < 1e-10 or abs(g1 - g0) < 1e-14:
            break
        a0, a1, g0 = a1, a1 - g1 * (a1 - a0) / (g1 - g0), g1
        g1 = slope(a1)
    out = q.copy()
    out[_ANKLE[foot]] = a1
    return out


@cache
def grounded(motion: str, view_deg: float, seed: int
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Image landmarks, noisy world landmarks, true angles, times, true markers ``[T, M, 3]``
    and which foot stands ``[T]`` (0 right, 1 left) of one grounded take."""
    rng = np.random.default_rng(seed)
    kin, cam = Kinematics(TRUE_SHAPE), Camera.default(W, H)
    fn = {"squat": squat, "walk": walk}[motion]
    n = int(FPS * SECONDS)
    heading = rotvec_to_matrix(np.array([0.0, math.radians(view_deg), 0.0]))
    bias = _bone_bias(rng, n)
    images, worlds, truth, markers, stance = [], [], [], [], []
    root, lock, planted = np.array([0.0, 0.1, 3.0]), -1, np.zeros(3)
    for i in range(n):
        q, tilt, _ = fn((i / FPS) % 2.0 / 2.0)
        R_root = heading @ CAM_FROM_REST @ rotvec_to_matrix(np.array([0.0, 0.0, -math.radians(tilt)]))
        X0 = kin.pose(R_root, np.zeros(3), q).markers
        foot = max((0, 1), key=lambda k: X0[_HEELS[k], 1])  # the lower heel stands (y is down)
        for k in (0, 1) if motion == "squat" else (foot,):
            q = _flat(kin, R_root, q, k)
        X0 = kin.pose(R_root, np.zeros(3), q).markers
        if foot != lock:  # a new stance: the foot is put down where it is
            lock, planted = foot, root + X0[_HEELS[foot]]
        root = planted - X0[_HEELS[lock]]
        X = kin.pose(R_root, root, q).markers
        img, wld = np.full((33, 2), np.nan), np.full((33, 3), np.nan)
        hips = X[[m for m, (lm, _, _) in enumerate(MARKERS) if lm in (23, 24)]].mean(axis=0)
        for m, (lm, seg, _) in enumerate(MARKERS):
            img[lm] = [cam.f * X[m, 0] / X[m, 2] + cam.cx, cam.f * X[m, 1] / X[m, 2] + cam.cy]
            wld[lm] = X[m] - hips
            wld[lm, 2] += bias[i, seg]
        images.append(img + rng.normal(0.0, 2.0, img.shape))
        worlds.append(wld + rng.normal(0.0, 0.03, wld.shape))
        truth.append([math.degrees(q[_CH.index(c)]) * DOFS[_CH.index(c)].sign for c in CHANNELS])
        markers.append(X)
        stance.append(lock)
    return (np.array(images), np.array(worlds), np.array(truth), np.arange(n) / FPS, np.array(markers),
            np.array(stance))


@cache
def offline_error(motion: str, view_deg: float, seed: int, with_contact: bool) -> np.ndarray:
    """MAE per channel of ``CHANNELS`` of the offline fit of one grounded take (after 1 s)."""
    images, worlds, truth, t, _, _ = grounded(motion, view_deg, seed)
    vis = _visibility()
    obs = [observation(img, wld, vis, (W, H)) for img, wld in zip(images, worlds, strict=True)]
    fits = fit_sequence(t, obs, contact=ContactSettings() if with_contact else None)
    return angle_mae(fits, truth, t, int(FPS), _angles_through_table)


def test_on_a_grounded_squat_at_30_degrees_contact_brings_knee_and_hip_within_5_degrees() -> None:
    with_c = np.mean([offline_error("squat", 30.0, s, True) for s in SEEDS], axis=0)
    without = np.mean([offline_error("squat", 30.0, s, False) for s in SEEDS], axis=0)
    report = {c: (round(float(a), 1), round(float(b), 1))
              for c, a, b in zip(CHANNELS, with_c, without, strict=True)}
    assert (with_c[LEGS] <= 5.0).all(), f"knee/hip MAE above 5 deg (with contact, without): {report}"
    assert with_c[LEGS].mean() < without[LEGS].mean() - 1.0, f"contact no better (with, without): {report}"


def test_contact_is_found_where_a_foot_stands_in_a_grounded_walk() -> None:
    images, _, _, t, markers, stance = grounded("walk", 30.0, SEEDS[0])
    found = contact_frames(t, images, markers[:, 0, 2], Camera.default(W, H).f)
    standing = np.stack([stance == 0, stance == 1], axis=1)
    wrong = found & ~standing  # a swinging foot taken as standing is the harmful error
    assert wrong.mean() < 0.02, f"{wrong.mean():.1%} of the foot-frames taken as standing are swinging"
    assert (found & standing).sum() > 0.6 * standing.sum(), "most of each stance is missed"


@pytest.mark.parametrize("motion", ["walk", "squat"])
def test_balance_gives_the_up_direction(motion: str) -> None:
    """Walking passes the centre of mass over the standing foot; the synthetic squat is not
    balanced (nothing in it holds the centre of mass over the feet), so it is looser."""
    _, _, _, t, markers, stance = grounded(motion, 30.0, SEEDS[0])
    both = np.ones((len(t), 2), dtype=bool)
    standing = np.stack([stance == 0, stance == 1], axis=1) if motion == "walk" else both
    up = balance_up(markers, standing)
    assert up is not None
    error = math.degrees(math.acos(float(up @ UP)))
    assert error < (3.0 if motion == "walk" else 8.0), f"up {up.round(3)} is {error:.1f} deg off"


def test_the_floor_moves_each_spot_along_its_ray_onto_the_plane() -> None:
    n, d = UP, -1.0  # a floor 1 m below the camera
    spot = Spot(foot=0, frames=np.arange(3), points=np.array([[0.1, 1.03, 3.0], [0.2, 0.98, 3.2]]))
    other = Spot(foot=1, frames=np.arange(3, 5), points=np.array([[-0.2, 1.0, 3.1], [-0.1, 1.0, 3.3]]))
    floor = fit_floor([spot, other], n)
    assert floor is not None
    assert math.degrees(math.acos(float(floor[0] @ n))) < 3.0  # 3 cm of scatter over 0.4 m
    heights = np.concatenate([spot.points, other.points]) @ floor[0] - floor[1]
    assert np.abs(heights).max() < 0.03, heights
    targets = contact_targets([spot], (n, d), 5, len(MARKERS))
    heel, toe = FOOT_MARKERS[0]
    for m, p in ((heel, spot.points[0]), (toe, spot.points[1])):
        got = targets[0, m]
        assert got @ n == pytest.approx(d, abs=1e-9)
        np.testing.assert_allclose(np.cross(got, p), 0.0, atol=1e-9)  # on the point's own ray
    assert np.isnan(targets[3:]).all() and np.isnan(np.delete(targets[0], [heel, toe], axis=0)).all()


def test_a_floor_met_by_grazing_rays_is_refused() -> None:
    """Moved along a ray that meets the floor at 5 degrees, a centimetre of the floor's height
    error is 11 cm of depth; a plane that contains the rays determines no depth at all."""
    pts = np.array([[0.0, 0.9, 3.0], [0.2, 0.9, 3.0]])
    spot = Spot(foot=0, frames=np.arange(3), points=pts)
    assert fit_floor([spot], UP) is not None  # rays at 16.7 degrees to a level floor
    grazing = np.cross(pts[0] / np.linalg.norm(pts[0]), [1.0, 0.0, 0.0])  # both rays lie in this plane
    grazing = grazing / np.linalg.norm(grazing) * (1.0 if grazing @ UP > 0 else -1.0)
    assert fit_floor([spot], grazing) is None


def test_a_spot_above_the_floor_gets_no_target_and_one_below_is_moved_up() -> None:
    """A foot that slows down while lifted is not standing; no foot stands under the floor."""
    floor = (UP, -1.0)  # 1 m below the camera
    lifted = Spot(foot=0, frames=np.arange(3), points=np.array([[0.0, 0.9, 3.0], [0.2, 0.9, 3.0]]))
    sunk = Spot(foot=1, frames=np.arange(3, 6), points=np.array([[0.0, 1.1, 3.0], [0.2, 1.1, 3.0]]))
    targets = contact_targets([lifted, sunk], floor, 6, len(MARKERS))
    assert np.isnan(targets[:3]).all()
    heel, toe = FOOT_MARKERS[1]
    np.testing.assert_allclose(targets[3:, [heel, toe]] @ UP, -1.0, atol=1e-9)
