"""The body-model fit on synthetic MediaPipe-like landmarks of a known skeleton.

A skeleton of known dimensions squats and walks in front of a pinhole camera 3 m away, at 30
and 60 degrees between the optical axis and the subject's sagittal plane. Its image landmarks
get 2 px noise; its world landmarks get MediaPipe-like errors: a depth bias per bone (sigma
10 cm, held for two seconds, on the landmarks the bone carries; MediaPipe's world landmarks are
each regressed relative to the hip centre, so the biases are not summed down the chain) plus
3 cm noise per frame.

Every figure is the mean over four noise seeds (``SEEDS``, a block taken as it came, not
picked): one seed decides which bones' depth is biased which way, and single seeds differ by
several degrees. What the fit achieves (the live, causal fit, which estimates the dimensions
itself, read through the table):
- at 60 degrees: knee and hip flexion within the issue's 5 degrees MAE, where the naive
  3-point formulas on those world landmarks are not (or the test would not test the fit);
- at 30 degrees: knee and hip within 6.5 degrees and better than the naive formulas, but the
  5 degrees are missed on most seeds (a strict xfail: it fails loudly once they are met);
- elbows: no worse than the naive formulas in every take (walk at 30 degrees by only 0.2),
  but 5 degrees not met (strict xfails): a 10 cm bias on each end of a 30 cm upper arm flips
  its depth; the fit tries each arm's mirrored depth every frame (``core.bodyfit.hypotheses``)
  and keeps the cheaper one, which brings 12-24 degrees down to 7.5-9.5 at 60 degrees and
  12.5-18 at 30; what is left is mostly the bias itself, not a flip.
See docs/bodyfit.md.
"""

from __future__ import annotations

import math
from functools import cache

import numpy as np
import pytest

from core.bodyfit import BodyFitter, BodyShape, fit_sequence, observation
from core.bodyfit.kinematics import Kinematics, elementary, matrix_to_rotvec, rotvec_to_matrix
from core.bodyfit.skeleton import CAM_FROM_REST, DOFS, MARKERS, N_DOF, PARENT, SEGMENTS
from core.bodyfit.solver import Camera
from core.extractor import extract_batch
from core.filters import FilterSpec
from core.tables import load_table

FPS, SECONDS, W, H = 30.0, 6.0, 1080, 1920
TRUE_SHAPE = BodyShape(hip_width=0.24, trunk=0.52, shoulder_width=0.36, thigh=0.44, shank=0.42,
                       heel_back=0.05, heel_down=0.07, foot=0.22, upper_arm=0.30, forearm=0.27)
CHANNELS = [f"{j}_{s}" for j in ("knee_angle", "hip_flexion", "elbow_flex") for s in ("r", "l")]
_CH = [d.channel for d in DOFS]
_LM = {"shoulder": (12, 11), "elbow": (14, 13), "wrist": (16, 15), "hip": (24, 23), "knee": (26, 25),
       "ankle": (28, 27)}


def _q(**deg: float) -> np.ndarray:
    q = np.zeros(len(DOFS))
    for name, value in deg.items():
        k = _CH.index(name)
        q[k] = math.radians(value) / DOFS[k].sign
    return q


def squat(phase: float) -> tuple[np.ndarray, float, float]:
    """Joint angles, trunk tilt (deg) and forward travel (m) at ``phase`` in [0, 1)."""
    d = 0.5 - 0.5 * math.cos(2 * math.pi * phase)  # 0 standing .. 1 deepest
    q = _q(hip_flexion_r=85 * d, hip_flexion_l=85 * d, knee_angle_r=5 + 100 * d, knee_angle_l=5 + 100 * d,
           ankle_angle_r=25 * d, ankle_angle_l=25 * d, arm_flex_r=75 * d, arm_flex_l=75 * d,
           elbow_flex_r=15 + 45 * d, elbow_flex_l=15 + 45 * d, hip_adduction_r=-5, hip_adduction_l=-5)
    return q, 35 * d, 0.0


def walk(phase: float) -> tuple[np.ndarray, float, float]:
    s = math.sin(2 * math.pi * phase)
    lead = math.sin(2 * math.pi * phase + 0.6)
    swing_r, swing_l = max(0.0, lead), max(0.0, -lead)
    q = _q(hip_flexion_r=5 + 25 * s, hip_flexion_l=5 - 25 * s, knee_angle_r=8 + 55 * swing_r,
           knee_angle_l=8 + 55 * swing_l, ankle_angle_r=-5 + 10 * s, ankle_angle_l=-5 - 10 * s,
           arm_flex_r=-20 * s, arm_flex_l=20 * s, elbow_flex_r=30 - 15 * s, elbow_flex_l=30 + 15 * s)
    return q, 5.0, 0.6 * phase


def scene(motion, view_deg: float, seed: int):  # type: ignore[no-untyped-def]
    """Image landmarks, noisy world landmarks, true angles and times of one synthetic take."""
    rng = np.random.default_rng(seed)
    kin, cam = Kinematics(TRUE_SHAPE), Camera.default(W, H)
    n = int(FPS * SECONDS)
    heading = rotvec_to_matrix(np.array([0.0, math.radians(view_deg), 0.0]))
    bias = _bone_bias(rng, n)
    images, worlds, truth = [], [], []
    for i in range(n):
        q, tilt, travel = motion((i / FPS) % 2.0 / 2.0)
        R_root = heading @ CAM_FROM_REST @ rotvec_to_matrix(np.array([0.0, 0.0, -math.radians(tilt)]))
        forward = R_root[:, 0] * np.array([1.0, 0.0, 1.0])
        t_root = np.array([0.0, 0.1, 3.0]) + travel * forward
        posed = kin.pose(R_root, t_root, q)
        img = np.full((33, 2), np.nan)
        wld = np.full((33, 3), np.nan)
        X = posed.markers
        hips = X[[m for m, (lm, _, _) in enumerate(MARKERS) if lm in (23, 24)]].mean(axis=0)
        for m, (lm, _, _) in enumerate(MARKERS):
            img[lm] = [cam.f * X[m, 0] / X[m, 2] + cam.cx, cam.f * X[m, 1] / X[m, 2] + cam.cy]
            wld[lm] = X[m] - hips
            wld[lm, 2] += bias[i, MARKERS[m][1]]
        images.append(img + rng.normal(0.0, 2.0, img.shape))
        worlds.append(wld + rng.normal(0.0, 0.03, wld.shape))
        truth.append([math.degrees(q[_CH.index(c)]) * DOFS[_CH.index(c)].sign for c in CHANNELS])
    return np.array(images), np.array(worlds), np.array(truth), np.arange(n) / FPS


def _bone_bias(rng: np.random.Generator, n: int) -> np.ndarray:
    """Depth error of each segment's landmarks ``[T, 12]``: one bias per bone (sigma 10 cm, new
    every 2 s); the pelvis's hip landmarks have none (the world landmarks' origin)."""
    hold = int(2 * FPS)
    per_bone = np.repeat(rng.normal(0.0, 0.10, (n // hold + 1, len(SEGMENTS))), hold, axis=0)[:n]
    per_bone[:, 0] = 0.0
    return per_bone


def _visibility() -> np.ndarray:
    vis = np.zeros(33)
    vis[[lm for lm, _, _ in MARKERS]] = 1.0
    return vis


def _angles_through_table(R: np.ndarray, root: np.ndarray, t: np.ndarray) -> np.ndarray:
    series = extract_batch(load_table("mediapipe_fit"), R, t, segments=SEGMENTS, root=root,
                           filter=FilterSpec(kind="none"))
    names = [c.name for c in series.channels]
    return series.angles[:, [names.index(c) for c in CHANNELS]]


def _naive(world: np.ndarray) -> np.ndarray:
    def angle(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
        u, v = a - b, c - b
        cos = np.sum(u * v, -1) / np.linalg.norm(u, axis=-1) / np.linalg.norm(v, axis=-1)
        return np.degrees(np.arccos(np.clip(cos, -1, 1)))

    out = []
    for name in CHANNELS:
        side = 0 if name.endswith("_r") else 1
        P = {k: world[:, v[side]] for k, v in _LM.items()}
        if name.startswith("knee"):
            out.append(180 - angle(P["hip"], P["knee"], P["ankle"]))
        elif name.startswith("hip"):
            out.append(180 - angle(P["shoulder"], P["hip"], P["knee"]))
        else:
            out.append(180 - angle(P["shoulder"], P["elbow"], P["wrist"]))
    return np.stack(out, axis=1)


SEEDS = (100, 101, 102, 103)
MOTIONS = {"squat": squat, "walk": walk}
LEGS = [i for i, c in enumerate(CHANNELS) if not c.startswith("elbow")]
ARMS = [i for i, c in enumerate(CHANNELS) if c.startswith("elbow")]


@cache
def live_seed(motion: str, view_deg: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """MAE per channel of ``CHANNELS`` (deg) of the live fit and of the naive formulas on one
    take, after its first two seconds (the dimensions are still being learnt)."""
    images, worlds, truth, t = scene(MOTIONS[motion], view_deg, seed=seed)
    fitter, vis = BodyFitter(), _visibility()
    fits = [fitter.fit(float(ti), observation(img, wld, vis, (W, H)))
            for ti, img, wld in zip(t, images, worlds, strict=True)]
    assert all(f.valid for f in fits[1:]), [f.reason for f in fits if not f.valid][:3]
    got = _angles_through_table(np.stack([f.R for f in fits]), np.stack([f.root for f in fits]), t)
    skip = int(2 * FPS)
    return (np.nanmean(np.abs(got[skip:] - truth[skip:]), axis=0),
            np.nanmean(np.abs(_naive(worlds)[skip:] - truth[skip:]), axis=0))


def live_errors(motion: str, view_deg: float
                ) -> tuple[np.ndarray, np.ndarray, dict[str, tuple[float, float]]]:
    """``live_seed``'s two MAE vectors as means over ``SEEDS``, and a readable report."""
    runs = [live_seed(motion, view_deg, seed) for seed in SEEDS]
    fit, naive = np.mean([r[0] for r in runs], axis=0), np.mean([r[1] for r in runs], axis=0)
    report = {c: (round(float(a), 1), round(float(b), 1))
              for c, a, b in zip(CHANNELS, fit, naive, strict=True)}
    return fit, naive, report


@pytest.mark.parametrize("motion", ["squat", "walk"])
def test_at_60_degrees_the_live_fit_reads_knee_and_hip_within_5_degrees_where_the_naive_formulas_do_not(
        motion: str) -> None:
    fit, naive, report = live_errors(motion, 60.0)
    assert (fit[LEGS] <= 5.0).all(), f"knee/hip MAE above 5 deg (fit, naive): {report}"
    assert (naive[LEGS] > 5.0).any(), f"the naive formulas pass too, the scene is too easy: {report}"


@pytest.mark.parametrize("motion", ["squat", "walk"])
def test_at_30_degrees_the_live_fit_reads_knee_and_hip_within_6_5_degrees_and_beats_the_naive_formulas(
        motion: str) -> None:
    fit, naive, report = live_errors(motion, 30.0)
    assert (fit[LEGS] <= 6.5).all(), f"knee/hip MAE above 6.5 deg (fit, naive): {report}"
    assert (fit[LEGS] < naive[LEGS]).all(), f"knee/hip no better than the naive formulas: {report}"


@pytest.mark.xfail(strict=True, reason="issue 13's 5 deg for knee and hip at a 30 deg view: not met yet")
@pytest.mark.parametrize("motion", ["squat", "walk"])
def test_at_30_degrees_knee_and_hip_are_within_5_degrees_for_every_seed(motion: str) -> None:
    for seed in SEEDS:
        fit, _ = live_seed(motion, 30.0, seed)
        assert (fit[LEGS] <= 5.0).all(), f"seed {seed}: {dict(zip(CHANNELS, fit.round(1), strict=True))}"


@pytest.mark.xfail(strict=True, reason="issue 13's 5 deg for elbow flexion, live: not met (7.5-18 deg; the "
                   "offline opt-in arms' route reads 3.0-5.2 at the takes' image noise, docs/bodyfit.md)")
@pytest.mark.parametrize("view_deg", [30.0, 60.0])
@pytest.mark.parametrize("motion", ["squat", "walk"])
def test_elbow_flexion_is_within_5_degrees(motion: str, view_deg: float) -> None:
    fit, _, report = live_errors(motion, view_deg)
    assert (fit[ARMS] <= 5.0).all(), f"elbow MAE above 5 deg (fit, naive): {report}"


@pytest.mark.parametrize("view_deg", [30.0, 60.0])
@pytest.mark.parametrize("motion", ["squat", "walk"])
def test_elbow_flexion_is_no_worse_than_the_naive_formulas(motion: str, view_deg: float) -> None:
    fit, naive, report = live_errors(motion, view_deg)
    assert (fit[ARMS] <= naive[ARMS]).all(), f"elbow worse than the naive formulas (fit, naive): {report}"


def test_the_offline_fit_is_at_least_as_good_as_the_live_fit() -> None:
    images, worlds, truth, t = scene(squat, 60.0, seed=7)
    vis = _visibility()
    obs = [observation(img, wld, vis, (W, H)) for img, wld in zip(images, worlds, strict=True)]
    live = BodyFitter()
    live_fits = [live.fit(float(ti), o) for ti, o in zip(t, obs, strict=True)]
    offline_fits = fit_sequence(t, obs)
    errs = []
    for fits in (live_fits, offline_fits):
        got = _angles_through_table(np.stack([f.R for f in fits]), np.stack([f.root for f in fits]), t)
        errs.append(float(np.nanmean(np.abs(got[int(FPS):] - truth[int(FPS):]))))
    assert errs[1] <= errs[0] + 0.5, f"offline MAE {errs[1]:.2f} vs live {errs[0]:.2f} deg"


def test_the_fit_estimates_the_body_dimensions_from_the_world_landmarks() -> None:
    images, worlds, _, t = scene(walk, 30.0, seed=3)
    fitter, vis = BodyFitter(), _visibility()
    for ti, img, wld in zip(t, images, worlds, strict=True):
        fitter.fit(float(ti), observation(img, wld, vis, (W, H)))
    shape = fitter.shape
    assert shape is not None
    for name in ("thigh", "shank", "upper_arm", "forearm", "hip_width", "trunk"):
        assert getattr(shape, name) == pytest.approx(getattr(TRUE_SHAPE, name), rel=0.12), name


def test_the_analytic_jacobian_matches_finite_differences() -> None:
    rng = np.random.default_rng(0)
    kin = Kinematics(TRUE_SHAPE)
    R0, t0 = rotvec_to_matrix(rng.normal(size=3)), np.array([0.1, 0.2, 3.0])
    q0 = rng.normal(size=len(DOFS)) * 0.5
    base = kin.pose(R0, t0, q0)
    eps = 1e-6
    for k in range(N_DOF):
        d = np.zeros(N_DOF)
        d[k] = eps
        moved = kin.pose(rotvec_to_matrix(d[:3]) @ R0, t0 + d[3:6], q0 + d[6:])
        np.testing.assert_allclose((moved.markers - base.markers) / eps, base.J[:, :, k], atol=1e-4,
                                   err_msg=f"pose-vector entry {k}")


def test_bad_landmark_arrays_are_rejected_with_the_shape_expected() -> None:
    with pytest.raises(ValueError, match=r"image landmarks: expected shape \[33, 2\], got \[32, 2\]"):
        observation(np.zeros((32, 2)), np.zeros((33, 3)), np.ones(33), (640, 480))
    with pytest.raises(ValueError, match=r"image size: expected positive pixels"):
        observation(np.zeros((33, 2)), np.zeros((33, 3)), np.ones(33), (0, 480))


def test_the_batched_kinematics_match_the_joint_by_joint_definition() -> None:
    rng = np.random.default_rng(1)
    kin = Kinematics(TRUE_SHAPE)
    R0, t0, q = rotvec_to_matrix(rng.normal(size=3)), np.array([0.0, 0.1, 2.5]), rng.normal(size=len(DOFS))
    posed = kin.pose(R0, t0, q)
    offsets = TRUE_SHAPE.joint_offsets()
    R, origin = [R0], [t0]
    for s in range(1, len(SEGMENTS)):  # R_child = R_parent Rz Rx Ry, the DOFs in Z, X, Y order
        p = PARENT[s]
        Rs = R[p]
        for k in [k for k, d in enumerate(DOFS) if d.segment == s]:
            Rs = Rs @ elementary(DOFS[k].axis, q[k])
        R.append(Rs)
        origin.append(origin[p] + R[p] @ offsets[s])
    np.testing.assert_allclose(posed.R, np.stack(R), atol=1e-12)
    np.testing.assert_allclose(posed.origin, np.stack(origin), atol=1e-12)


def test_a_missing_limb_landmark_does_not_stop_the_fit_and_a_missing_torso_is_named() -> None:
    images, worlds, _, _ = scene(squat, 60.0, seed=5)
    vis = _visibility()
    image, world = images[0].copy(), worlds[0].copy()
    image[27], world[27] = np.nan, np.nan  # the left ankle, lost
    fitted = BodyFitter().fit(0.0, observation(image, world, vis, (W, H)))
    assert fitted.valid and np.isfinite(fitted.R).all(), fitted.reason
    image[[11, 12]], world[[11, 12]] = np.nan, np.nan  # both shoulders
    lost = BodyFitter(shape=TRUE_SHAPE).fit(0.0, observation(image, world, vis, (W, H)))
    assert not lost.valid and "torso" in lost.reason


@pytest.mark.parametrize("angle", [0.0, 0.3, math.pi - 1e-8])
def test_rotation_vectors_round_trip_near_a_half_turn_too(angle: float) -> None:
    axis = np.array([1.0, -1.0, 0.5]) / 1.5  # mixed signs: the half-turn case must keep them
    R = rotvec_to_matrix(axis * angle)
    np.testing.assert_allclose(rotvec_to_matrix(matrix_to_rotvec(R)), R, atol=1e-7)
