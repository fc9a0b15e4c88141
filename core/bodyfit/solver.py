"""One frame's fit: the residuals, their Jacobian and damped Gauss-Newton steps.

Terms (each a residual divided by its standard deviation, so the cost is a sum of squares):
- image: each marker's pinhole projection against MediaPipe's image landmark, pixels, weighted
  by the landmark's visibility, with a Huber loss (a misplaced landmark pulls linearly); each
  landmark's sigma in proportion to COCO's annotation spread for its keypoint (``LANDMARK_SPREAD``);
- depth prior: each bone's direction (unit vector) against MediaPipe's world landmarks', per
  camera axis (x and y tightly, z loosely: the world landmarks' depth is the least reliable
  part), weighted by visibility, Huber too; for the thighs and shanks only the depth component
  (the image fixes their direction across it; ``FitSettings.legs_depth_only``);
- joint limits: a soft hinge outside each DOF's anatomical range (``calibrations/joint_limits.json``);
- continuity: the joint angles and root against a prior pose (the previous frame's solution
  when live, a smoothed trajectory offline);
- the lumbar joint toward zero (see ``core.bodyfit.skeleton`` on the trunk-tilt split);
- opt-in: hip adduction and rotation toward zero (``FitSettings.sigma_hip_adduction_deg``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from core.bodyfit.arms import SHOULDER_DOFS, ShoulderLimits
from core.bodyfit.kinematics import Kinematics, Posed, matrix_to_rotvec, rotvec_to_matrix
from core.bodyfit.skeleton import DOFS, MARKERS, N_DOF
from core.limits import JointLimits, load_joint_limits

__all__ = ["BONES", "LANDMARK_SPREAD", "Camera", "FitSettings", "Observation", "Pose", "Prior", "Terms",
           "cost_function", "solve", "terms"]

Float = NDArray[np.float64]
_HIPS = [i for i, (lm, _, _) in enumerate(MARKERS) if lm in (23, 24)]
#: COCO's per-keypoint standard deviations of human annotation (the OKS constants, relative to
#: the person's size), by MediaPipe landmark; heels and toes, which COCO lacks, take the ankle's.
#: The hips, where no joint is visible, are the least certain (pose estimators' hip centres also
#: carry a systematic 30-50 mm error where the ankle's is 1-15 mm: Needham et al. 2021, Sci Rep
#: 11:20673), the wrists the most certain.
LANDMARK_SPREAD: dict[int, float] = {11: 0.079, 12: 0.079, 13: 0.072, 14: 0.072, 15: 0.062, 16: 0.062,
                                     23: 0.107, 24: 0.107, 25: 0.087, 26: 0.087, 27: 0.089, 28: 0.089,
                                     29: 0.089, 30: 0.089, 31: 0.089, 32: 0.089}
_SPREAD = np.array([LANDMARK_SPREAD[lm] for lm, _, _ in MARKERS])
_RELATIVE_SIGMA = _SPREAD / _SPREAD.mean()
_LUMBAR = [k for k, d in enumerate(DOFS) if d.channel in ("lumbar_extension", "lumbar_bending")]
_LUMBAR_X = [6 + k for k in _LUMBAR]
_HIP_ADD = [k for k, d in enumerate(DOFS) if d.channel.startswith("hip_adduction_")]
_HIP_ROT = [k for k, d in enumerate(DOFS) if d.channel.startswith("hip_rotation_")]
_DIAG = (np.arange(N_DOF), np.arange(N_DOF))
_EMPTY = np.zeros(0)
_M = {lm: i for i, (lm, _, _) in enumerate(MARKERS)}
#: Marker pairs whose direction the depth prior compares (MediaPipe landmark indices).
_BONES = [(24, 23), (12, 11), (24, 12), (23, 11),
          (24, 26), (26, 28), (28, 30), (30, 32), (23, 25), (25, 27), (27, 29), (29, 31),
          (12, 14), (14, 16), (11, 13), (13, 15)]
#: ``BONES[j]``: the markers (indices into ``MARKERS``) at the ends of the depth prior's bone ``j``.
BONES = tuple((_M[a], _M[b]) for a, b in _BONES)
_BA = np.array([_M[a] for a, _ in _BONES])
_BB = np.array([_M[b] for _, b in _BONES])
#: The thighs and shanks: long bones whose direction across the image the image landmarks fix
#: (a few degrees at 7 px over 150-250 px), so the depth prior uses only their depth component.
_LEGS = np.array([(a, b) in {(24, 26), (26, 28), (23, 25), (25, 27)} for a, b in _BONES])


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
    #: each landmark's image sigma in proportion to its ``LANDMARK_SPREAD``, their mean over the
    #: fitted landmarks kept at ``sigma_image``; False: one sigma for all
    relative_sigmas: bool = True
    sigma_world_xy: float = 0.1  # bone direction (unit vector) components across the image
    sigma_world_z: float = 0.15  # and along the optical axis: MediaPipe's depth is the weak part
    legs_depth_only: bool = True  # thighs and shanks: the world landmarks' depth component only
    huber: float = 2.0  # in standard deviations
    sigma_limit_deg: float = 2.0
    sigma_step_deg: float = 15.0  # joint-angle change per 1/30 s from the prior pose
    sigma_step_m: float = 0.05  # root translation change per 1/30 s
    sigma_lumbar_deg: float = 3.0
    #: hip adduction and hip rotation toward zero (deg; None, the default: no prior). Opt-in:
    #: 20 deg on adduction moves cam01's hip flexion below the naive formulas' but biases a
    #: still 25 deg abduction seen from the side by 1.9 deg (the stick figures' 1 deg fails),
    #: and no sigma does both (docs/bodyfit.md, "The hips' pose prior")
    sigma_hip_adduction_deg: float | None = None
    sigma_hip_rotation_deg: float | None = None
    #: a standing foot's heel and toe against their contact targets (offline, ``core.bodyfit.contact``)
    sigma_contact_m: float = 0.02
    #: beyond this distance (m) from its target a standing foot is pulled with a constant force
    #: (Huber): about twice MediaPipe's held depth error of a limb bone (8-16 cm on the
    #: development views, docs/bodyfit.md), the most a floor should move a foot along its ray
    contact_huber_m: float = 0.2
    min_visibility: float = 0.1
    iterations: int = 1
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
    """Per-DOF hinge bounds (rad); none on the shoulders' Euler angles, whose limits apply to
    the table's readout instead (``core.bodyfit.arms``)."""
    lo, hi = np.empty(len(DOFS)), np.empty(len(DOFS))
    for k, d in enumerate(DOFS):
        a, b = limits.anatomical(d.channel)
        a, b = math.radians(a) * d.sign, math.radians(b) * d.sign
        lo[k], hi[k] = min(a, b), max(a, b)
    shoulders = [k for dofs in SHOULDER_DOFS for k in dofs[:3]]
    lo[shoulders], hi[shoulders] = -np.inf, np.inf
    return lo, hi


class Terms:
    """Residual assembly for one observation (``terms`` makes one); its per-marker weights
    ``w``, targets ``uv``, bone directions ``bone_dir`` and sigmas are read by the arms' own
    refinement (``core.bodyfit.hypotheses``)."""

    def __init__(self, obs: Observation, settings: FitSettings, limits: tuple[Float, Float, ShoulderLimits],
                 prior: Prior | None, contact: Float | None = None) -> None:
        self.obs, self.s, self.prior = obs, settings, prior
        #: contact targets ``[M, 3]`` (camera frame, m; NaN for a marker without one) or None
        self.contact_idx = _EMPTY.astype(np.int64)
        self.contact_pts = np.zeros((0, 3))
        if contact is not None:
            has = np.isfinite(contact).all(axis=1)
            self.contact_idx = np.flatnonzero(has)
            self.contact_pts = contact[has]
        self.lo, self.hi, self.shoulders = limits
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
        if settings.relative_sigmas:  # the image term only: the depth prior keeps its weights
            self.w = self.w / _RELATIVE_SIGMA
        self.sig_px = settings.sigma_image * obs.image_side
        self.sig_w = np.array([settings.sigma_world_xy, settings.sigma_world_xy, settings.sigma_world_z])
        inv = 1.0 / self.sig_w  # per component; the arms' own refinement (``armfit``) uses sig_w
        self.inv_sig_w = np.tile(inv, (len(_BONES), 1))  # [bones, 3]; 0: a component not compared
        if settings.legs_depth_only:
            self.inv_sig_w[_LEGS, :2] = 0.0
        self.sig_limit = math.radians(settings.sigma_limit_deg)
        self.sig_lumbar = math.radians(settings.sigma_lumbar_deg)
        #: the hips' pose prior: DOF indices and 1 / sigma (rad) of each
        hip = [(k, sigma) for dofs, sigma in ((_HIP_ADD, settings.sigma_hip_adduction_deg),
                                              (_HIP_ROT, settings.sigma_hip_rotation_deg))
               if sigma is not None for k in dofs]
        self.hip_idx = np.array([k for k, _ in hip], dtype=np.int64)
        self.hip_inv = np.array([1.0 / math.radians(sigma) for _, sigma in hip])
        self.inv_step = np.zeros(N_DOF)
        if prior is not None:
            scale = max(prior.dt * 30.0, 1e-3) ** 0.5  # a random walk: sigma grows with sqrt(dt)
            self.inv_step[:] = 1.0 / (math.radians(settings.sigma_step_deg) * scale)
            self.inv_step[3:6] = 1.0 / (settings.sigma_step_m * scale)

    def evaluate(self, posed: Posed, pose: Pose, *, jacobian: bool = True
                 ) -> tuple[float, Float, Float]:
        """Cost, gradient ``J^T r [N_DOF]`` and Gauss-Newton matrix ``J^T J`` at ``posed``
        (the last two empty when not ``jacobian``). The priors' Jacobians are diagonal, so they
        are added to the diagonal directly instead of as rows."""
        r_img, J_img = self._image(posed, jacobian)
        r_wld, J_wld = self._world(posed, jacobian)
        r_pri, d_pri = self._diagonal(pose)
        cost = float(r_img @ r_img + r_wld @ r_wld + np.sum(r_pri * r_pri))
        r_con = J_con = None
        if self.contact_idx.size:
            r3, w = self._contact(posed)
            r_con = (r3 * w[:, None]).reshape(-1)
            cost += float(r_con @ r_con)
            if jacobian:
                J = posed.J[self.contact_idx] / self.s.sigma_contact_m * w[:, None, None]
                J_con = J.reshape(-1, N_DOF)
        if not jacobian:
            return cost + self.shoulders.evaluate(pose.q), _EMPTY, _EMPTY
        H = J_img.T @ J_img + J_wld.T @ J_wld
        H[_DIAG] += np.sum(d_pri * d_pri, axis=0)
        g = J_img.T @ r_img + J_wld.T @ r_wld + np.sum(d_pri * r_pri, axis=0)
        if r_con is not None and J_con is not None:
            H += J_con.T @ J_con
            g += J_con.T @ r_con
        cost += self.shoulders.evaluate(pose.q, g, H)
        return cost, g, H

    def _contact(self, posed: Posed) -> tuple[Float, Float]:
        """The standing feet's markers against their targets ``[K, 3]`` (in sigmas) and their
        Huber weights ``[K]``: a target the foot is far from (a stance found in a foot that only
        slowed down) pulls with a bounded force, so the image keeps the foot where it is seen."""
        r = (posed.markers[self.contact_idx] - self.contact_pts) / self.s.sigma_contact_m
        k = self.s.contact_huber_m / self.s.sigma_contact_m
        norm = np.sqrt(np.sum(r * r, axis=1))
        return r, np.where(norm > k, np.sqrt(k / np.maximum(norm, 1e-12)), 1.0)

    def contact_cost(self, posed: Posed) -> float:
        """The contact term's part of ``evaluate``'s cost at ``posed`` (0 without targets)."""
        if not self.contact_idx.size:
            return 0.0
        r, w = self._contact(posed)
        return float(np.sum((r * w[:, None]) ** 2))

    def _image(self, posed: Posed, jacobian: bool) -> tuple[Float, Float]:
        X = posed.markers
        z = np.maximum(X[:, 2], 1e-3)
        f = self.obs.camera.f
        u = f * X[:, 0] / z + self.obs.camera.cx
        v = f * X[:, 1] / z + self.obs.camera.cy
        r = np.stack([u - self.uv[:, 0], v - self.uv[:, 1]], axis=1) / self.sig_px  # [M, 2]
        if not jacobian:
            return self._robust(r, None)
        d = np.zeros((len(z), 2, 3))
        d[:, 0, 0] = d[:, 1, 1] = f / z
        d[:, 0, 2] = -f * X[:, 0] / z**2
        d[:, 1, 2] = -f * X[:, 1] / z**2
        J = np.einsum("mab,mbn->man", d, posed.J) / self.sig_px
        return self._robust(r, J)

    def _world(self, posed: Posed, jacobian: bool) -> tuple[Float, Float]:
        """Each bone's direction against the world landmarks' (unit vectors, per camera axis)."""
        X = posed.markers
        v = X[_BB] - X[_BA]
        length = np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-6)
        r = (v / length - self.bone_dir) * self.inv_sig_w
        if not jacobian:
            return self._robust(r, None, self.bone_w)
        J = (posed.J[_BB] - posed.J[_BA]) / length[:, :, None] * self.inv_sig_w[:, :, None]
        return self._robust(r, J, self.bone_w)

    def _robust(self, r: Float, J: Float | None, weights: Float | None = None) -> tuple[Float, Float]:
        """Visibility weights and a Huber loss as IRLS weights, flattened to rows."""
        k = self.s.huber
        norm = np.sqrt(np.sum(r * r, axis=1))
        huber = np.where(norm > k, np.sqrt(k / np.maximum(norm, 1e-12)), 1.0)
        w = ((self.w if weights is None else weights) * huber)[:, None]
        rows = (r * w).reshape(-1)
        if J is None:
            return rows, _EMPTY
        return rows, (J * w[:, :, None]).reshape(-1, N_DOF)

    def _diagonal(self, pose: Pose) -> tuple[Float, Float]:
        """The priors as ``r [3, N_DOF]`` with diagonal Jacobians ``d [3, N_DOF]``: joint
        limits, the lumbar (and opt-in hip) prior and continuity (zero rows where a term does
        not apply)."""
        r, d = np.zeros((3, N_DOF)), np.zeros((3, N_DOF))
        q = pose.q
        over, under = q > self.hi, q < self.lo
        r[0, 6:] = (np.where(over, q - self.hi, 0.0) + np.where(under, q - self.lo, 0.0)) / self.sig_limit
        d[0, 6:] = (over | under) / self.sig_limit
        r[1, _LUMBAR_X] = q[_LUMBAR] / self.sig_lumbar
        d[1, _LUMBAR_X] = 1.0 / self.sig_lumbar
        if self.hip_idx.size:  # the lumbar row: the hips' DOFs are other columns
            r[1, 6 + self.hip_idx] = q[self.hip_idx] * self.hip_inv
            d[1, 6 + self.hip_idx] = self.hip_inv
        if self.prior is not None:
            prior = self.prior.pose
            r[2, :3] = matrix_to_rotvec(pose.R_root @ prior.R_root.T)
            r[2, 3:6] = pose.t_root - prior.t_root
            r[2, 6:] = q - prior.q
            r[2] *= self.inv_step
            d[2] = self.inv_step
        return r, d


_LIMITS: dict[tuple[str, float], tuple[Float, Float, ShoulderLimits]] = {}


def solve(kin: Kinematics, obs: Observation, start: Pose, *, settings: FitSettings,
          prior: Prior | None, iterations: int, limits: JointLimits | None = None,
          terms: Terms | None = None) -> tuple[Pose, Posed, float]:
    """Levenberg-Marquardt from ``start``: the fitted pose, its evaluation and final cost.
    ``terms``, if given, must be ``terms(obs, settings=settings, prior=prior, limits=limits)``
    (made once per frame when the arms' test reads them too).

    Floating-point trouble (wild landmarks, a singular system) never raises: it shows as a
    non-finite cost or pose, which the caller treats as a failed fit."""
    with np.errstate(all="ignore"):
        if terms is None:
            terms = Terms(obs, settings, _bounds(limits, settings), prior)
        return _iterate(kin, terms, start, settings.damping, iterations)


def _bounds(limits: JointLimits | None, settings: FitSettings) -> tuple[Float, Float, ShoulderLimits]:
    jl = limits or load_joint_limits()
    key = (jl.source_path or jl.id, settings.sigma_limit_deg)
    bounds = _LIMITS.get(key)
    if bounds is None:
        bounds = _LIMITS[key] = (*_limits(jl), ShoulderLimits(jl, math.radians(settings.sigma_limit_deg)))
    return bounds


def terms(obs: Observation, *, settings: FitSettings, prior: Prior | None = None,
          limits: JointLimits | None = None, contact: Float | None = None) -> Terms:
    """The fit's residual terms of ``obs`` (see ``Terms``); ``contact [M, 3]``: targets of the
    standing feet's markers (NaN where none)."""
    return Terms(obs, settings, _bounds(limits, settings), prior, contact)


def cost_function(obs: Observation, *, settings: FitSettings, prior: Prior | None = None,
                  limits: JointLimits | None = None) -> Callable[[Pose, Posed], float]:
    """The fit's cost of ``obs`` as a function of ``(pose, posed)`` (``posed`` its evaluation)."""
    terms = Terms(obs, settings, _bounds(limits, settings), prior)

    def cost(pose: Pose, posed: Posed) -> float:
        with np.errstate(all="ignore"):
            return terms.evaluate(posed, pose, jacobian=False)[0]

    return cost


def _iterate(kin: Kinematics, terms: Terms, start: Pose, damping: float, iterations: int
             ) -> tuple[Pose, Posed, float]:
    pose = start
    posed = kin.pose(pose.R_root, pose.t_root, pose.q)
    cost, g, H = terms.evaluate(posed, pose)
    lam = damping
    for i in range(iterations):
        damped = H + lam * (np.diag(np.diag(H)) + np.eye(N_DOF))
        try:
            step = np.asarray(np.linalg.solve(damped, -g), dtype=np.float64)
        except np.linalg.LinAlgError:
            break
        if not np.isfinite(step).all():
            break
        trial = Pose(R_root=rotvec_to_matrix(step[:3]) @ pose.R_root, t_root=pose.t_root + step[3:6],
                     q=pose.q + step[6:])
        last = i == iterations - 1  # the last trial's Jacobian would not be used
        trial_posed = kin.pose(trial.R_root, trial.t_root, trial.q)
        cost2, g2, H2 = terms.evaluate(trial_posed, trial, jacobian=not last)
        if np.isfinite(cost2) and cost2 < cost:
            pose, posed, cost, g, H = trial, trial_posed, cost2, g2, H2
            lam = max(lam / 3.0, 1e-6)
        else:
            lam *= 10.0
    return pose, posed, cost
