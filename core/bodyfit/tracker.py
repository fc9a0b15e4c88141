"""The causal body-model fit: one ``BodyFitter`` per person stream, one ``fit`` per frame.

Each frame is fitted by a few damped Gauss-Newton steps warm-started from the previous frame's
solution, which is also the continuity prior, so the fit is causal and live. The body's
dimensions come from the world landmarks seen so far (medians, re-estimated every
``shape_every`` frames over at most ``shape_window`` frames) unless a ``BodyShape`` is given.
The first frame, and any frame after the person was lost, starts from the landmark rig's
rotations (``core.rig.landmark_rig``) and iterates longer.

Output rotations are seg2world in the *rig world* (X toward the camera, Y up, Z toward the
image's left; ``core.rig.landmark_rig``), the root in metres in the same axes (camera at the
origin), so the frames read exactly like the rig's with the table's geometric definitions.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.bodyfit.armlengths import DEFAULT_ARM_LENGTHS, ArmLengths, ArmLengthSettings, image_extent
from core.bodyfit.arms import ARMS
from core.bodyfit.contact import ContactSettings
from core.bodyfit.hypotheses import DEFAULT_ARM_CHOICE, ArmChoice, choose_arms
from core.bodyfit.kinematics import Kinematics
from core.bodyfit.livecontact import LiveContact
from core.bodyfit.skeleton import DOFS, MARKERS, PARENT, SEGMENTS, BodyShape, estimate_shape
from core.bodyfit.solver import Camera, FitSettings, Observation, Pose, Prior, solve, terms
from core.limits import JointLimits
from core.rig.landmark_rig import LANDMARKS, RIG_FROM_MEDIAPIPE, rig_rotations

__all__ = ["BodyFitter", "FitFrame", "initial_pose", "observation"]

Float = NDArray[np.float64]
_TORSO = [LANDMARKS.index(n) for n in ("left_hip", "right_hip", "left_shoulder", "right_shoulder")]


@dataclass(frozen=True, slots=True)
class FitFrame:
    """One fitted frame: ``R [12, 3, 3]`` seg2world and ``root [3]`` (m) in the rig world,
    the pose itself (camera frame), its cost per residual and whether it is usable."""

    t: float
    R: Float
    root: Float
    pose: Pose | None
    cost: float
    valid: bool
    reason: str = ""


def observation(image: ArrayLike, world: ArrayLike, visibility: ArrayLike, image_size: tuple[int, int],
                camera: Camera | None = None, focal_factor: float = 0.9) -> Observation:
    """Validate one frame of landmarks: ``image [33, >=2]`` pixels, ``world [33, >=3]`` metres,
    ``visibility [33]``, ``image_size (width, height)`` pixels."""
    n = len(LANDMARKS)
    img = np.asarray(image, dtype=np.float64)
    wld = np.asarray(world, dtype=np.float64)
    vis = np.asarray(visibility, dtype=np.float64)
    if img.ndim != 2 or img.shape[0] != n or img.shape[1] < 2:
        raise ValueError(f"image landmarks: expected shape [{n}, 2], got {list(img.shape)}")
    if wld.ndim != 2 or wld.shape[0] != n or wld.shape[1] < 3:
        raise ValueError(f"world landmarks: expected shape [{n}, 3], got {list(wld.shape)}")
    if vis.shape != (n,):
        raise ValueError(f"visibility: expected shape [{n}], got {list(vis.shape)}")
    w, h = int(image_size[0]), int(image_size[1])
    cam = camera or Camera.default(w, h, focal_factor)
    return Observation(image=img[:, :2], world=wld[:, :3], visibility=vis, camera=cam,
                       image_side=float(max(w, h)))


def initial_pose(obs: Observation, shape: BodyShape) -> Pose | None:
    """A starting pose from the landmark rig's rotations and the torso's apparent size."""
    R_rig = rig_rotations(obs.world)
    if not np.isfinite(R_rig[:2]).all():  # pelvis and torso: hips and shoulders
        return None
    R_cam = RIG_FROM_MEDIAPIPE.T @ R_rig  # rig world -> camera axes
    q = np.zeros(len(DOFS))
    for s in range(1, len(SEGMENTS)):
        if not np.isfinite(R_cam[s]).all():  # a limb the rig cannot build: start it at rest
            R_cam[s] = R_cam[PARENT[s]]
            continue
        local = R_cam[PARENT[s]].T @ R_cam[s]
        zxy = _zxy(local)
        for k, d in enumerate(DOFS):
            if d.segment == s:
                q[k] = zxy[{2: 0, 0: 1, 1: 2}[d.axis]]
    q[[k for k, d in enumerate(DOFS) if d.channel.startswith("lumbar_")]] = 0.0
    px = obs.image[_TORSO]
    if not np.isfinite(px).all():
        return None
    hips, shoulders = px[:2].mean(axis=0), px[2:].mean(axis=0)
    torso_px = float(np.linalg.norm(shoulders - hips))
    z = obs.camera.f * shape.trunk / max(torso_px, 1.0)
    cam = obs.camera
    t = np.array([(hips[0] - cam.cx) * z / cam.f, (hips[1] - cam.cy) * z / cam.f, z])
    return Pose(R_root=R_cam[0], t_root=t, q=q)


def _zxy(R: Float) -> tuple[float, float, float]:
    """Body-fixed Z, X, Y Euler angles (rad) of ``R = Rz(a) Rx(b) Ry(c)``."""
    b = math.asin(max(-1.0, min(1.0, R[2, 1])))
    a = math.atan2(-R[0, 1], R[1, 1])
    c = math.atan2(-R[2, 0], R[2, 2])
    return a, b, c


class BodyFitter:
    """The causal fit for one person (see module docstring); not thread-safe. ``ground``: how
    standing feet are found and held on the floor from the frames seen so far
    (``core.bodyfit.livecontact``; e.g. ``core.bodyfit.contact.DEFAULT_CONTACT``), None (the
    default): not at all; a frame given ``prior`` or ``contact`` (the offline smoother's passes)
    does not use it. Off by default: on the dev views it helps the live fit (16.6 / 14.5 ->
    13.6 / 14.4) but on the grounded synthetic squat at 30 deg it hurts (6.5 -> 7.0) and its
    cost per frame sits at the fit's 5 ms p99 budget (docs/bodyfit.md). ``ground_ramp``
    (frames; None: off): the contact term weakened while a stance is young (its sigma times
    ``ground_ramp / n`` over its first ``n < ground_ramp`` frames, ``core.bodyfit.livecontact``);
    at 600 no synthetic take gets worse by more than 0.05 and the grounded squats' legs improve
    (6.5 -> 6.1 at 30 deg, 3.7 -> 3.3 at 60), but the 100-frame dev views barely move (0.02 / 0.03),
    so it is not the default either (docs/bodyfit.md). ``arm_lengths``: the
    arms' lengths from the image seen so far (``core.bodyfit.armlengths``), None (the default):
    the world landmarks'; off by default: the synthetic elbows improve (11.7 -> 9.0 deg) but the
    side raise's hips at 30 deg get worse (docs/bodyfit.md, "The arms")."""

    def __init__(self, settings: FitSettings | None = None, *, shape: BodyShape | None = None,
                 limits: JointLimits | None = None, shape_every: int = 15, shape_window: int = 900,
                 max_cost: float = 25.0, arm_choice: ArmChoice | None = DEFAULT_ARM_CHOICE,
                 ground: ContactSettings | None = None, ground_ramp: int | None = None,
                 arm_lengths: ArmLengthSettings | None = DEFAULT_ARM_LENGTHS) -> None:
        self.settings = settings or FitSettings()
        #: the arms' lengths from the image seen so far (``core.bodyfit.armlengths``); None: the
        #: world landmarks' (a given ``shape`` is never changed)
        self._arms = None if arm_lengths is None or shape is not None else ArmLengths(
            arm_lengths, window=shape_window)
        #: ground contact from the frames seen so far (``core.bodyfit.livecontact``); None: off
        self._ground = None if ground is None else LiveContact(ground, window=shape_window,
                                                               ramp_frames=ground_ramp)
        self.arm_choice = arm_choice
        self._tests = 0  # frames the arm choice ran on (it alternates between the arms)
        self._fixed_shape = shape
        self._limits = limits
        self._shape_every, self._window, self._max_cost = shape_every, shape_window, max_cost
        self._world_buf = np.zeros((shape_window, len(LANDMARKS), 3))
        self._vis_buf = np.zeros((shape_window, len(LANDMARKS)))
        self._kin: Kinematics | None = Kinematics(shape) if shape is not None else None
        self._last: Pose | None = None
        self._last_t: float | None = None
        self._prev: Pose | None = None
        self._prev_t: float | None = None
        self.velocity_gain = 0.8
        self._frames = 0

    @property
    def shape(self) -> BodyShape | None:
        return self._kin.shape if self._kin is not None else None

    def reset(self) -> None:
        """Forget the previous pose (a new person, or a cut)."""
        self._last, self._last_t = None, None
        self._prev, self._prev_t = None, None
        if self._ground is not None:
            self._ground.reset()

    def fit(self, t: float, obs: Observation, *, prior: Pose | None = None,
            contact: Float | None = None) -> FitFrame:
        """Fit frame ``obs`` at time ``t`` (s). ``prior`` replaces the previous frame's pose as the
        continuity prior (the offline smoother's trajectory); ``contact [M, 3]`` targets of the
        standing feet's markers (camera frame; NaN where none; ``core.bodyfit.contact``)."""
        self._update_shape(obs)
        if self._kin is None:
            return self._missing(t, "body dimensions not yet known")
        dt = 1 / 30 if self._last_t is None else max(abs(t - self._last_t), 1e-3)
        start = self._last
        iterations = self.settings.iterations
        if self.arm_choice is not None:  # the arms are compared on a fit one step further on
            iterations += self.arm_choice.fit_steps
        if start is None or (self._last_t is not None and abs(t - self._last_t) > 0.5):
            start = initial_pose(obs, self._kin.shape)
            iterations = self.settings.first_iterations
            if start is None:
                return self._missing(t, "no usable torso landmarks")
        pri = prior if prior is not None else self._predicted(t)
        continuity = None if pri is None else Prior(pri, dt)
        live = self._ground if contact is None and prior is None else None
        if live is not None:
            contact = live.targets(t, obs.image, obs.visibility, None if self._last is None else
                                   float(self._last.t_root[2]), obs.camera.f, self.settings.min_visibility,
                                   len(MARKERS))
        free = None
        with_contact = self.settings
        if live is not None and contact is not None:  # the ramp: a young stance's spot pulls weakly
            sigma = live.sigma(self.settings.sigma_contact_m)
            if sigma != self.settings.sigma_contact_m:
                with_contact = replace(self.settings, sigma_contact_m=sigma)
        if live is not None and contact is not None and iterations >= 2:
            # the steps before the last without the contact term: the stance's spot is built from
            # that free fit, so the targets do not feed back into the spot they come from
            free_terms = terms(obs, settings=self.settings, prior=continuity, limits=self._limits)
            start, free, _ = solve(self._kin, obs, start, settings=self.settings, prior=continuity,
                                   iterations=iterations - 1, limits=self._limits, terms=free_terms)
            iterations = 1
            fit_terms = copy.copy(free_terms)  # the same terms with the contact targets added
            has = np.isfinite(contact).all(axis=1)
            fit_terms.contact_idx, fit_terms.contact_pts = np.flatnonzero(has), contact[has]
            fit_terms.s = with_contact
        else:
            fit_terms = terms(obs, settings=with_contact, prior=continuity, limits=self._limits,
                              contact=contact)
        pose, posed, cost = solve(self._kin, obs, start, settings=self.settings, prior=continuity,
                                  iterations=iterations, limits=self._limits, terms=fit_terms)
        # whether the fit converged is read from the landmarks' terms: a contact target the foot
        # is far from (a stance found in a foot that only slowed down) is no failed fit
        fitted = cost - fit_terms.contact_cost(posed)
        per = fitted / max(1, int(np.count_nonzero(obs.visibility >= self.settings.min_visibility)))
        if not (np.isfinite(posed.R).all() and np.isfinite(posed.origin).all() and per < self._max_cost):
            if live is not None:
                live.update(None)
            self.reset()
            return self._missing(t, f"the fit did not converge (cost {per:.1f} per landmark)")
        switched: list[str] = []
        if self.arm_choice is not None:
            self._tests += 1
            arms = (ARMS[self._tests % 2],) if self.arm_choice.alternate else ARMS
            pose, posed, switched = choose_arms(
                self._kin, obs, pose, posed, continuity, settings=self.settings,
                limits=self._limits, choice=self.arm_choice, arms=arms, terms=fit_terms)
        self._prev, self._prev_t = (self._last, self._last_t) if self._last is not None else (None, None)
        if switched:  # a jump between hypotheses is no velocity to extrapolate
            self._prev, self._prev_t = None, None
        self._last, self._last_t = pose, t
        if live is not None:
            live.update(posed.markers if free is None else free.markers)
        if self._arms is not None:
            self._arms.add(image_extent(obs.image, obs.visibility, posed.markers, obs.camera.f,
                                        self.settings.min_visibility))
        R = RIG_FROM_MEDIAPIPE @ posed.R
        root = RIG_FROM_MEDIAPIPE @ posed.origin[0]
        return FitFrame(t=t, R=R, root=root, pose=pose, cost=per, valid=True)

    def _predicted(self, t: float) -> Pose | None:
        """The previous pose moved on at the last frame's velocity (damped by ``velocity_gain``)
        to ``t``: the continuity prior."""
        last, prev = self._last, self._prev
        if last is None or prev is None or self._last_t is None or self._prev_t is None:
            return last
        gain = self.velocity_gain * (t - self._last_t) / max(self._last_t - self._prev_t, 1e-3)
        return Pose(R_root=last.R_root, t_root=last.t_root + gain * (last.t_root - prev.t_root),
                    q=last.q + gain * (last.q - prev.q))

    def seed(self, pose: Pose) -> None:
        """Start the next frame from ``pose`` (a few steps, not a restart from the rig)."""
        self._last = pose
        self._prev = None

    @staticmethod
    def missing(t: float, reason: str) -> FitFrame:
        """An unusable frame at ``t`` with ``reason``."""
        nan = np.full((len(SEGMENTS), 3, 3), np.nan)
        return FitFrame(t=t, R=nan, root=np.full(3, np.nan), pose=None, cost=math.inf, valid=False,
                        reason=reason)

    def _missing(self, t: float, reason: str) -> FitFrame:
        if self._arms is not None:  # no fitted frame: the image lengths' frame-to-frame steps skip it
            self._arms.gap()
        return self.missing(t, reason)

    def _update_shape(self, obs: Observation) -> None:
        """Keep the world landmarks of the last ``shape_window`` frames and re-estimate the
        dimensions every ``shape_every`` frames while fewer than ``shape_window / 6`` frames
        were seen, every ``10 x shape_every`` after that (refined slowly; cheap per frame)."""
        if self._fixed_shape is not None:
            return
        slot = self._frames % self._window
        self._world_buf[slot] = obs.world
        self._vis_buf[slot] = obs.visibility
        self._frames += 1
        every = self._shape_every if self._frames < self._window // 6 else 10 * self._shape_every
        if self._kin is not None and self._frames % every:
            return
        n = min(self._frames, self._window)
        shape = estimate_shape(self._world_buf[:n], self._vis_buf[:n])
        if shape is not None and self._arms is not None:
            upper, fore = self._arms.blended(shape.upper_arm, shape.forearm)
            shape = replace(shape, upper_arm=upper, forearm=fore)
        if shape is not None and (self._kin is None or shape != self._kin.shape):
            self._kin = Kinematics(shape)
