"""One frame's fit: the residuals, their Jacobian and damped Gauss-Newton steps.

Terms (each a residual divided by its standard deviation, so the cost is a sum of squares):
- image: each marker's pinhole projection against MediaPipe's image landmark, pixels, weighted
  by the landmark's visibility, with a Huber loss (a misplaced landmark pulls linearly);
- depth prior: each marker relative to the hip centre against MediaPipe's world landmark
  relative to its hip centre, metres, per camera axis (x and y tightly, z loosely: the world
  landmarks' depth is the least reliable part), weighted by visibility, Huber too;
- joint limits: a soft hinge outside each DOF's anatomical range (``calibrations/joint_limits.json``);
- continuity: the joint angles and root against a prior pose (the previous frame's solution
  when live, a smoothed trajectory offline);
- the lumbar joint toward zero (see ``core.bodyfit.skeleton`` on the trunk-tilt split).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from core.bodyfit.kinematics import Kinematics, Posed, rotvec_to_matrix
from core.bodyfit.skeleton import DOFS, MARKERS, N_DOF
from core.limits import JointLimits, load_joint_limits

__all__ = ["Camera", "FitSettings", "Observation", "Pose", "Prior", "solve"]

Float = NDArray[np.float64]
_HIPS = [i for i, (lm, _, _) in enumerate(MARKERS) if lm in (23, 24)]
_LUMBAR = [k for k, d in enumerate(DOFS) if d.channel in ("lumbar_extension", "lumbar_bending")]
_M = {lm: i for i, (lm, _, _) in enumerate(MARKERS)}
#: Marker pairs whose direction the depth prior compares (MediaPipe landmark indices).
_BONES = [(24, 23), (12, 11), (24, 12), (23, 11),
          (24, 26), (26, 28), (28, 30), (30, 32), (23, 25), (25, 27), (27, 29), (29, 31),
          (12, 14), (14, 16), (11, 13), (13, 15)]
_BA = np.array([_M[a] for a, _ in _BONES])
_BB = np.array([_M[b] for _, b in _BONES])


@dataclass(frozen=True, slots=True)
class Camera:
    """Pinhole intrinsics in pixels: focal length ``f`` and principal point ``(cx, cy)``."""

    f: float
    cx: float
    cy: float

    @classmethod
    def default(cls, width: int, height: int, focal_factor: float = 0.9) -> Camera:
        """``f = focal_factor x`` the longer image side, principal point at the centre: a
        typical webcam or phone field of view (about 58 degrees across the longer side)."""
        if width <= 0 or height <= 0:
            raise ValueError(f"image size: expected positive pixels, got {width} x {height}")
        return cls(f=focal_factor * max(width, height), cx=width / 2.0, cy=height / 2.0)


@dataclass(frozen=True, slots=True)
class FitSettings:
    """Standard deviations of the fit's terms, and its iteration counts."""

    sigma_image: float = 0.004  # image landmark noise, as a fraction of the longer image side
    sigma_world_xy: float = 0.1  # bone direction (unit vector) components across the image
    sigma_world_z: float = 0.15  # and along the optical axis: MediaPipe's depth is the weak part
    huber: float = 2.0  # in standard deviations
    sigma_limit_deg: float = 2.0
    sigma_step_deg: float = 15.0  # joint-angle change per 1/30 s from the prior pose
    sigma_step_m: float = 0.05  # root translation change per 1/30 s
    sigma_lumbar_deg: float = 3.0
    min_visibility: float = 0.1
    iterations: int = 4
    first_iterations: int = 40
    damping: float = 1e-3


@dataclass(frozen=True, slots=True)
class Observation:
    """One frame of MediaPipe output: image landmarks ``image [33, 2]`` (pixels), world
    landmarks ``world [33, 3]`` (metres, camera axes, hip-centred) and ``visibility [33]``."""

    image: Float
    world: Float
    visibility: Float
    camera: Camera
    image_side: float  # the longer image side, pixels


@dataclass(frozen=True, slots=True)
class Pose:
    """Root rotation ``R_root`` (seg2cam), translation ``t_root`` (m), joint angles ``q`` (rad)."""

    R_root: Float
    t_root: Float
    q: Float


@dataclass(frozen=True, slots=True)
class Prior:
    """A pose the fit is pulled toward, with the time step it stands for (s)."""

    pose: Pose
    dt: float


def _limits(limits: JointLimits) -> tuple[Float, Float]:
    lo, hi = np.empty(len(DOFS)), np.empty(len(DOFS))
    for k, d in enumerate(DOFS):
        a, b = limits.anatomical(d.channel)
        a, b = math.radians(a) * d.sign, math.radians(b) * d.sign
        lo[k], hi[k] = min(a, b), max(a, b)
    return lo, hi


class _Terms:
    """Residual assembly for one observation."""

    def __init__(self, obs: Observation, settings: FitSettings, limits: tuple[Float, Float],
                 prior: Prior | None) -> None:
        self.obs, self.s, self.prior = obs, settings, prior
        self.lo, self.hi = limits
        idx = np.array([lm for lm, _, _ in MARKERS])
        vis = np.clip(obs.visibility[idx], 0.0, 1.0)
        finite = np.isfinite(obs.image[idx]).all(axis=1) & np.isfinite(obs.world[idx]).all(axis=1)
        self.w = np.where(finite & (vis >= settings.min_visibility), np.sqrt(vis), 0.0)
        self.uv = np.where(finite[:, None], obs.image[idx], 0.0)
        world = np.where(finite[:, None], obs.world[idx], 0.0)
        self.world_rel = world - world[_HIPS].mean(axis=0)
        bone = world[_BB] - world[_BA]
        n = np.linalg.norm(bone, axis=1, keepdims=True)
        self.bone_dir = bone / np.maximum(n, 1e-6)
        self.bone_w = np.where(n[:, 0] > 1e-6, np.minimum(self.w[_BA], self.w[_BB]), 0.0)
        self.sig_px = settings.sigma_image * obs.image_side
        self.sig_w = np.array([settings.sigma_world_xy, settings.sigma_world_xy, settings.sigma_world_z])

    def evaluate(self, posed: Posed, pose: Pose) -> tuple[Float, Float]:
        """Residuals ``r`` and Jacobian ``J [len(r), N_DOF]`` at ``posed``."""
        rs = [self._image(posed), self._world(posed), self._limit(pose), self._lumbar(pose)]
        if self.prior is not None:
            rs.append(self._continuity(pose, self.prior))
        r = np.concatenate([a for a, _ in rs])
        J = np.concatenate([b for _, b in rs])
        return r, J

    def _image(self, posed: Posed) -> tuple[Float, Float]:
        X = posed.markers
        z = np.maximum(X[:, 2], 1e-3)
        f = self.obs.camera.f
        u = f * X[:, 0] / z + self.obs.camera.cx
        v = f * X[:, 1] / z + self.obs.camera.cy
        r = np.stack([u - self.uv[:, 0], v - self.uv[:, 1]], axis=1) / self.sig_px  # [M, 2]
        d = np.zeros((len(z), 2, 3))
        d[:, 0, 0] = d[:, 1, 1] = f / z
        d[:, 0, 2] = -f * X[:, 0] / z**2
        d[:, 1, 2] = -f * X[:, 1] / z**2
        J = np.einsum("mab,mbn->man", d, posed.J) / self.sig_px
        return self._robust(r, J)

    def _world(self, posed: Posed) -> tuple[Float, Float]:
        """Each bone's direction against the world landmarks' (unit vectors, per camera axis)."""
        X = posed.markers
        v = X[_BB] - X[_BA]
        length = np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-6)
        r = (v / length - self.bone_dir) / self.sig_w
        J = (posed.J[_BB] - posed.J[_BA]) / length[:, :, None] / self.sig_w[None, :, None]
        return self._robust(r, J, self.bone_w)

    def _robust(self, r: Float, J: Float, weights: Float | None = None) -> tuple[Float, Float]:
        """Visibility weights and a Huber loss as IRLS weights, flattened to rows."""
        k = self.s.huber
        norm = np.sqrt(np.sum(r * r, axis=1))
        huber = np.where(norm > k, np.sqrt(k / np.maximum(norm, 1e-12)), 1.0)
        w = ((self.w if weights is None else weights) * huber)[:, None]
        return (r * w).reshape(-1), (J * w[:, :, None]).reshape(-1, N_DOF)

    def _limit(self, pose: Pose) -> tuple[Float, Float]:
        q, sig = pose.q, math.radians(self.s.sigma_limit_deg)
        over, under = q > self.hi, q < self.lo
        r = (np.where(over, q - self.hi, 0.0) + np.where(under, q - self.lo, 0.0)) / sig
        J = np.zeros((len(DOFS), N_DOF))
        J[np.arange(len(DOFS)), 6 + np.arange(len(DOFS))] = (over | under) / sig
        return r, J

    def _lumbar(self, pose: Pose) -> tuple[Float, Float]:
        sig = math.radians(self.s.sigma_lumbar_deg)
        J = np.zeros((len(_LUMBAR), N_DOF))
        J[np.arange(len(_LUMBAR)), [6 + k for k in _LUMBAR]] = 1.0 / sig
        return pose.q[_LUMBAR] / sig, J

    def _continuity(self, pose: Pose, prior: Prior) -> tuple[Float, Float]:
        scale = max(prior.dt * 30.0, 1e-3) ** 0.5  # a random walk: sigma grows with sqrt(dt)
        sq = math.radians(self.s.sigma_step_deg) * scale
        st = self.s.sigma_step_m * scale
        rot = _rotvec(pose.R_root @ prior.pose.R_root.T)
        r = np.concatenate([rot / sq, (pose.t_root - prior.pose.t_root) / st,
                            (pose.q - prior.pose.q) / sq])
        J = np.zeros((N_DOF, N_DOF))
        J[:3, :3] = np.eye(3) / sq
        J[3:6, 3:6] = np.eye(3) / st
        J[6:, 6:] = np.eye(len(DOFS)) / sq
        return r, J


def _rotvec(R: Float) -> Float:
    """Rotation matrix -> rotation vector (rad)."""
    c = max(-1.0, min(1.0, (np.trace(R) - 1.0) / 2.0))
    angle = math.acos(c)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if angle < 1e-9:
        return 0.5 * w
    s = math.sin(angle)
    if s < 1e-6:  # near a half-turn: the axis from the symmetric part
        axis = np.sqrt(np.maximum((np.diag(R) + 1.0) / 2.0, 0.0))
        return axis * angle
    out: Float = w * (angle / (2.0 * s))
    return out


_LIMITS: dict[str, tuple[Float, Float]] = {}


def solve(kin: Kinematics, obs: Observation, start: Pose, *, settings: FitSettings,
          prior: Prior | None, iterations: int, limits: JointLimits | None = None
          ) -> tuple[Pose, Posed, float]:
    """Levenberg-Marquardt from ``start``: the fitted pose, its evaluation and final cost."""
    jl = limits or load_joint_limits()
    bounds = _LIMITS.get(jl.source_path or jl.id)
    if bounds is None:
        bounds = _LIMITS[jl.source_path or jl.id] = _limits(jl)
    terms = _Terms(obs, settings, bounds, prior)
    pose = start
    posed = kin.pose(pose.R_root, pose.t_root, pose.q)
    r, J = terms.evaluate(posed, pose)
    cost = float(r @ r)
    lam = settings.damping
    for _ in range(iterations):
        H = J.T @ J
        g = J.T @ r
        damped = H + lam * (np.diag(np.diag(H)) + np.eye(N_DOF))
        step = np.asarray(np.linalg.solve(damped, -g), dtype=np.float64)
        trial = Pose(R_root=rotvec_to_matrix(step[:3]) @ pose.R_root, t_root=pose.t_root + step[3:6],
                     q=pose.q + step[6:])
        if not np.isfinite(step).all():
            break
        with np.errstate(all="ignore"):  # a wild trial step is simply rejected below
            trial_posed = kin.pose(trial.R_root, trial.t_root, trial.q)
            r2, J2 = terms.evaluate(trial_posed, trial)
            cost2 = float(r2 @ r2)
        if np.isfinite(cost2) and cost2 < cost:
            pose, posed, r, J, cost = trial, trial_posed, r2, J2, cost2
            lam = max(lam / 3.0, 1e-6)
        else:
            lam *= 10.0
    return pose, posed, cost
