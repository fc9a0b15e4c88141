"""The offline fit: the same per-frame fit as a smoother over a whole recording.

Offline work may use the future, so: the body's dimensions come from every frame at once; the
causal fit runs forward and backward in time; each frame's two solutions are averaged and the
frame is fitted once more with that average as its continuity prior, with the standing feet
held on the floor (``contact``; ``core.bodyfit.contact``). Optionally (``bias``; off
by default, see ``core.bodyfit.depthbias``) MediaPipe's held depth bias per limb bone is then
estimated from that fit's geometry, taken out of the world landmarks, and the whole smoother
runs again on the corrected landmarks (``BiasSettings.rounds`` times, each from the last run's
fit; with ``arm_lengths`` the arms' lengths of the next run are the image's too).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import numpy as np
from numpy.typing import ArrayLike

from core.bodyfit.contact import (
    DEFAULT_CONTACT,
    ContactSettings,
    balance_up,
    contact_frames,
    contact_targets,
    fit_floor,
    stance_spots,
)
from core.bodyfit.depthbias import (
    DEFAULT_BIAS,
    BiasSettings,
    arm_lengths,
    corrected,
    depth_bias,
    joint_estimate,
)
from core.bodyfit.hypotheses import agree_arms
from core.bodyfit.kinematics import Kinematics, matrix_to_rotvec, rotvec_to_matrix
from core.bodyfit.skeleton import BodyShape, estimate_shape
from core.bodyfit.solver import FitSettings, Observation, Pose
from core.bodyfit.tracker import BodyFitter, FitFrame
from core.limits import JointLimits

__all__ = ["fit_sequence"]


def fit_sequence(t: ArrayLike, observations: Sequence[Observation | None], *,
                 settings: FitSettings | None = None, shape: BodyShape | None = None,
                 limits: JointLimits | None = None, bias: BiasSettings | None = DEFAULT_BIAS,
                 contact: ContactSettings | None = DEFAULT_CONTACT) -> list[FitFrame]:
    """Fit every frame of a recording (``None`` where no person was found); ``t [T]`` seconds,
    increasing. Returns one ``FitFrame`` per frame, invalid where the fit was not possible.
    ``bias``: how MediaPipe's held depth bias is estimated before a second run (None, the
    default: one run, MediaPipe's depth as it is). ``contact``: how standing feet are found and
    held in the final pass (``core.bodyfit.contact``; None: not at all)."""
    times = np.asarray(t, dtype=np.float64)
    if times.shape != (len(observations),):
        raise ValueError(f"t: expected shape [{len(observations)}], got {list(times.shape)}")
    seen = [o for o in observations if o is not None]
    if shape is None and seen:
        shape = estimate_shape(np.stack([o.world for o in seen]), np.stack([o.visibility for o in seen]))
    if shape is None:
        return [_missing(float(ti), "no body dimensions: too few usable frames") for ti in times]
    out = _smooth(times, observations, settings, shape, limits, contact)
    if bias is None:
        return out
    fs = settings or FitSettings()
    for _ in range(max(bias.rounds, 1)):  # each round from the previous round's fit
        poses = [f.pose if f.valid else None for f in out]
        est, shape = _bias(times, observations, poses, shape, fs, bias)
        fixed = [None if o is None else corrected(o, est[i], keep_sign=bias.keep_sign)
                 for i, o in enumerate(observations)]
        out = _smooth(times, fixed, settings, shape, limits, contact)
    return out


def _bias(times: np.ndarray, observations: Sequence[Observation | None], poses: Sequence[Pose | None],
          shape: BodyShape, settings: FitSettings, bias: BiasSettings) -> tuple[np.ndarray, BodyShape]:
    """MediaPipe's held depth bias per frame and limb bone (``core.bodyfit.depthbias``) and the
    body's dimensions for the next run: the arms' from the image where ``bias.arm_lengths``."""
    kin = Kinematics(shape)
    if not (bias.method == "joint" and bias.arm_lengths):
        return depth_bias(times, observations, poses, kin, settings=settings, bias=bias), shape
    est, length = joint_estimate(times, observations, poses, kin, settings=settings, bias=bias)
    upper, fore = arm_lengths(length)
    return bias.gain * est, replace(shape, upper_arm=upper or shape.upper_arm, forearm=fore or shape.forearm)


def _smooth(times: np.ndarray, observations: Sequence[Observation | None], settings: FitSettings | None,
            shape: BodyShape, limits: JointLimits | None, contact: ContactSettings | None
            ) -> list[FitFrame]:
    """The forward and backward causal passes and the final pass on their average (with the
    standing feet's contact targets from that average, unless ``contact`` is None)."""
    forward = _causal(times, observations, settings, shape, limits)
    backward = _causal(-times[::-1], observations[::-1], settings, shape, limits)[::-1]
    final = BodyFitter(settings, shape=shape, limits=limits, ground=None)
    out: list[FitFrame] = []
    kin = Kinematics(shape)
    means: list[Pose | None] = []
    for obs, f, b in zip(observations, forward, backward, strict=True):
        fp, bp = f.pose, b.pose
        if obs is not None and fp is not None and bp is not None:
            fp, bp = agree_arms(kin, obs, fp, bp, settings=final.settings, limits=limits)
        means.append(_mean_pose(fp, bp))
    targets = (None if contact is None else
               _contact_targets(times, observations, means, kin, contact, final.settings.min_visibility))
    frames = zip(times, observations, forward, backward, means, strict=True)
    for i, (ti, obs, f, b, mean) in enumerate(frames):
        if obs is None or mean is None:
            out.append(f if f.valid else b if b.valid else _missing(float(ti), f.reason or "no person found"))
            continue
        final.seed(mean)
        out.append(final.fit(float(ti), obs, prior=mean, contact=None if targets is None else targets[i]))
    return out


def _contact_targets(t: np.ndarray, observations: Sequence[Observation | None], poses: Sequence[Pose | None],
                     kin: Kinematics, settings: ContactSettings, min_visibility: float) -> np.ndarray | None:
    """The standing feet's marker targets ``[T, M, 3]`` from the smoothed poses, or None."""
    T = len(t)
    seen = [o for o, p in zip(observations, poses, strict=True) if o is not None and p is not None]
    if not seen:
        return None
    image = np.full((T, seen[0].image.shape[0], 2), np.nan)
    depth = np.full(T, np.nan)
    rows: list[np.ndarray | None] = []
    for i, (o, p) in enumerate(zip(observations, poses, strict=True)):
        if o is None or p is None:
            rows.append(None)
            continue
        X = kin.pose(p.R_root, p.t_root, p.q).markers
        rows.append(X)
        image[i] = np.where((o.visibility >= min_visibility)[:, None], o.image, np.nan)
        depth[i] = p.t_root[2]
    M = next(r for r in rows if r is not None).shape[0]
    markers = np.stack([np.full((M, 3), np.nan) if r is None else r for r in rows])
    con = contact_frames(t, image, depth, seen[0].camera.f, settings)
    spots = stance_spots(con, markers, settings)
    if not spots:
        return None
    floor = fit_floor(spots, balance_up(markers, con), settings) if settings.floor else None
    return contact_targets(spots, floor, T, M, settings)


def _causal(t: np.ndarray, observations: Sequence[Observation | None], settings: FitSettings | None,
            shape: BodyShape, limits: JointLimits | None) -> list[FitFrame]:
    # the passes are the live fit without its causal contact: the final pass has the whole take's
    fitter = BodyFitter(settings, shape=shape, limits=limits, ground=None)
    out = []
    for ti, obs in zip(t, observations, strict=True):
        out.append(fitter.fit(float(ti), obs) if obs is not None else _missing(float(ti), "no person found"))
    return out


def _mean_pose(a: Pose | None, b: Pose | None) -> Pose | None:
    if a is None or b is None:
        return a or b
    half = rotvec_to_matrix(0.5 * matrix_to_rotvec(b.R_root @ a.R_root.T))
    return Pose(R_root=half @ a.R_root, t_root=0.5 * (a.t_root + b.t_root), q=0.5 * (a.q + b.q))


def _missing(t: float, reason: str) -> FitFrame:
    return BodyFitter.missing(t, reason)
