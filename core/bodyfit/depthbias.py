"""MediaPipe's held depth bias per limb bone, estimated offline from the image geometry.

MediaPipe's world-landmark depth errors are biases held for seconds (on the development trial
unit-z errors of 0.2-0.4 held for the whole take), so a per-frame fit cannot tell them from the
truth. Over a recording it partly can: where a bone lies well out of the image plane, its image
landmarks and its length fix the magnitude of its depth,

    the distal end on its camera ray at the bone's length from the fitted proximal end,

much better than MediaPipe does (the depth's sensitivity to a pixel is ``a / |uz|`` times the
bone's apparent-length error, ``a`` its unit vector's extent across the image, ``uz`` along the
optical axis). The difference between MediaPipe's unit-z and that geometric one there estimates
the bias, which, held, corrects MediaPipe's depth in the neighbouring frames where the geometry
is weak. ``depth_bias`` makes the estimate (a weighted median over a sliding window, each sample
weighted by its variance), ``corrected`` applies it to one frame's world landmarks.

The bone length is the fitted skeleton's own (the per-person median of MediaPipe's world
lengths), so the corrected prior agrees with the image at the length the fit itself uses; a
length error ``dL`` moves the geometric ``uz`` by ``a^2 / |uz| x dL / L``, which enters the
samples' variance through the recording's own spread of MediaPipe's per-frame bone lengths.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from core.bodyfit.kinematics import Kinematics
from core.bodyfit.skeleton import MARKERS
from core.bodyfit.solver import FitSettings, Observation, Pose

__all__ = ["ARMS", "DEFAULT_BIAS", "LIMB_BONES", "SHANKS", "BiasSettings", "arm_lengths", "corrected",
           "depth_bias", "joint_estimate"]

Float = NDArray[np.float64]
#: Limb bones (MediaPipe landmark indices, proximal first) in chain order, so that rebuilding a
#: frame's world landmarks bone by bone moves each distal landmark after its proximal one.
LIMB_BONES: tuple[tuple[int, int], ...] = (
    (24, 26), (26, 28), (28, 30), (30, 32), (23, 25), (25, 27), (27, 29), (29, 31),
    (12, 14), (14, 16), (11, 13), (13, 15))
_M = {lm: i for i, (lm, _, _) in enumerate(MARKERS)}


@dataclass(frozen=True, slots=True)
class BiasSettings:
    """The estimate's window and sample gate."""

    #: half-width of the sliding window (s): MediaPipe's depth errors are held for seconds
    window_s: float = 1.0
    #: a sample is used where its geometric unit-z is at least this certain (1 sigma): better than
    #: the depth prior it corrects (``FitSettings.sigma_world_z``) when None
    max_sigma: float | None = None
    #: per-frame noise of MediaPipe's unit-z about its held bias, added to every sample's variance
    #: (so that no single frame dominates the median)
    noise: float = 0.05
    #: the least summed weight, in samples at ``max_sigma``, for a window to give an estimate
    min_samples: float = 3.0
    #: the least relative uncertainty of the bone's length against its image (the recording's
    #: own spread of MediaPipe's per-frame lengths is used where larger)
    length_sigma: float = 0.0
    #: which of ``LIMB_BONES`` are corrected (indices; all when None)
    bones: tuple[int, ...] | None = None
    #: "geometric": the bias from each well-conditioned frame's geometric depth at the fitted
    #: length; "joint": the bias and the bone's image length fitted together over the window
    method: str = "geometric"
    #: "joint": prior sigmas of the bone's length (relative to the fitted one) and of the bias
    sigma_length: float = 0.2
    sigma_bias: float = 0.3
    #: the fraction of the estimated bias taken out
    gain: float = 1.0
    #: never move a bone through the image plane (a corrected unit-z of the other sign: zero)
    keep_sign: bool = False
    #: "joint": also take the arms' lengths (upper arm, forearm) from the image, as the median
    #: of the windows' fitted ``L`` (``arm_lengths``), for the second run
    arm_lengths: bool = False
    #: how many times the estimate and the second run are made, each from the last run's fit
    rounds: int = 1


#: The shanks (indices into ``LIMB_BONES``).
SHANKS = (1, 5)
#: The upper arms and forearms (indices into ``LIMB_BONES``).
ARMS = (8, 9, 10, 11)
#: What ``fit_sequence`` uses by default: none. No setting improved both development views and
#: kept the bundled walking clip's gait checks (docs/bodyfit.md, "Tried: MediaPipe's held depth
#: bias"); ``fit_sequence(bias=BiasSettings(...))`` runs one.
DEFAULT_BIAS: BiasSettings | None = None


def depth_bias(t: Float, observations: Sequence[Observation | None], poses: Sequence[Pose | None],
               kin: Kinematics, *, settings: FitSettings, bias: BiasSettings | None = None) -> Float:
    """MediaPipe's unit-z bias ``[T, len(LIMB_BONES)]`` per frame and limb bone (its unit-z minus
    the geometric one), NaN where the window holds too few well-conditioned samples."""
    bs = bias or BiasSettings()
    if bs.method == "joint":
        return bs.gain * joint_estimate(t, observations, poses, kin, settings=settings, bias=bs)[0]
    gate = settings.sigma_world_z if bs.max_sigma is None else bs.max_sigma
    n, nb = len(observations), len(LIMB_BONES)
    diff = np.full((n, nb), np.nan)
    weight = np.zeros((n, nb))
    spread = np.maximum(_length_spread(observations), bs.length_sigma)
    chosen = range(nb) if bs.bones is None else bs.bones
    for i, (obs, pose) in enumerate(zip(observations, poses, strict=True)):
        if obs is None or pose is None:
            continue
        X = kin.pose(pose.R_root, pose.t_root, pose.q).markers
        cam = obs.camera
        sig_px = settings.sigma_image * obs.image_side
        for j in chosen:
            a, b = LIMB_BONES[j]
            if min(obs.visibility[a], obs.visibility[b]) < settings.min_visibility:
                continue
            mp = obs.world[b] - obs.world[a]
            mp_len = float(np.linalg.norm(mp))
            uv = obs.image[b]
            if not (mp_len > 1e-6 and np.isfinite(uv).all()):
                continue
            PA, PB = X[_M[a]], X[_M[b]]
            L = float(np.linalg.norm(PB - PA))
            ray = np.array([(uv[0] - cam.cx) / cam.f, (uv[1] - cam.cy) / cam.f, 1.0])
            ray /= np.linalg.norm(ray)
            proj = float(ray @ PA)
            disc = proj * proj - float(PA @ PA) + L * L
            if disc <= 0.0:  # the ray passes further than L from the proximal end: in-plane
                continue
            root = math.sqrt(disc)
            Q = min(((proj + root) * ray, (proj - root) * ray), key=lambda q: float(np.sum((q - PB) ** 2)))
            uz = float(Q[2] - PA[2]) / L
            across = math.sqrt(max(0.0, 1.0 - uz * uz))
            if abs(uz) < 1e-3:
                continue
            pixel = math.sqrt(2.0) * sig_px * float(Q[2]) / (cam.f * L)  # both ends' image noise
            var = (across / abs(uz)) ** 2 * (pixel**2 + (across * spread[j]) ** 2)
            if var > gate * gate:
                continue
            diff[i, j] = mp[2] / mp_len - uz
            weight[i, j] = min(float(obs.visibility[a]), float(obs.visibility[b])) / (var + bs.noise**2)
    out = np.full((n, nb), np.nan)
    least = bs.min_samples / (gate * gate + bs.noise**2)
    for i in range(n):
        near = np.abs(t - t[i]) <= bs.window_s
        for j in range(nb):
            w = weight[near, j]
            if w.sum() >= least:
                out[i, j] = _weighted_median(diff[near, j][w > 0], w[w > 0])
    return bs.gain * out


def corrected(obs: Observation, bias: Float, *, keep_sign: bool = False) -> Observation:
    """``obs`` with each limb bone's world direction moved to MediaPipe's unit-z minus ``bias``
    (``[len(LIMB_BONES)]``, NaN: unchanged), its length and its direction across the image kept
    in proportion; the distal landmarks are rebuilt down each chain."""
    W = obs.world.copy()
    for (a, b), beta in zip(LIMB_BONES, bias, strict=True):
        d = obs.world[b] - obs.world[a]
        length = float(np.linalg.norm(d))
        if not (np.isfinite(beta) and length > 1e-6 and np.isfinite(d).all()):
            W[b] = W[a] + d  # keep the bone as it was, moved with its proximal end
            continue
        u = d / length
        uz = float(np.clip(u[2] - beta, -1.0, 1.0))
        if keep_sign and uz * u[2] < 0.0:
            uz = 0.0
        xy = float(np.hypot(u[0], u[1]))
        k = math.sqrt(1.0 - uz * uz) / xy if xy > 1e-9 else 0.0
        W[b] = W[a] + length * np.array([u[0] * k, u[1] * k, uz])
    return replace(obs, world=W)


def _length_spread(observations: Sequence[Observation | None]) -> Float:
    """Each limb bone's relative spread of MediaPipe's per-frame world length over the recording
    (1.4826 x median absolute deviation over the median)."""
    out = np.zeros(len(LIMB_BONES))
    seen = [o for o in observations if o is not None]
    if not seen:
        return out
    W = np.stack([o.world for o in seen])
    for j, (a, b) in enumerate(LIMB_BONES):
        v = np.linalg.norm(W[:, b] - W[:, a], axis=1)
        v = v[np.isfinite(v)]
        if v.size:
            med = float(np.median(v))
            out[j] = 1.4826 * float(np.median(np.abs(v - med))) / med if med > 0 else 0.0
    return out


def _weighted_median(x: Float, w: Float) -> float:
    order = np.argsort(x)
    c = np.cumsum(w[order])
    return float(x[order][int(np.searchsorted(c, 0.5 * c[-1]))])


_GRID = np.linspace(-0.8, 0.8, 161)


def joint_estimate(t: Float, observations: Sequence[Observation | None], poses: Sequence[Pose | None],
                   kin: Kinematics, *, settings: FitSettings, bias: BiasSettings | None = None
                   ) -> tuple[Float, Float]:
    """Per window and bone: the bias ``b`` and length ``L`` that best explain the bone's image
    extent ``l_t = L sqrt(1 - (uz_t - b)^2)`` (``uz_t`` MediaPipe's unit-z), with priors on both;
    ``([T, len(LIMB_BONES)], [T, len(LIMB_BONES)])``, NaN where a window has too few samples."""
    bs = bias or BiasSettings(method="joint")
    n, nb = len(observations), len(LIMB_BONES)
    ell = np.full((n, nb), np.nan)
    uzm = np.full((n, nb), np.nan)
    sig = np.full((n, nb), np.nan)
    L0 = np.zeros(nb)
    chosen = range(nb) if bs.bones is None else bs.bones
    for i, (obs, pose) in enumerate(zip(observations, poses, strict=True)):
        if obs is None or pose is None:
            continue
        X = kin.pose(pose.R_root, pose.t_root, pose.q).markers
        sig_px = settings.sigma_image * obs.image_side
        for j in chosen:
            a, b = LIMB_BONES[j]
            PA, PB = X[_M[a]], X[_M[b]]
            L0[j] = float(np.linalg.norm(PB - PA))
            if min(obs.visibility[a], obs.visibility[b]) < settings.min_visibility:
                continue
            mp = obs.world[b] - obs.world[a]
            mp_len = float(np.linalg.norm(mp))
            d = obs.image[b] - obs.image[a]
            if not (mp_len > 1e-6 and np.isfinite(d).all()):
                continue
            z = 0.5 * float(PA[2] + PB[2])
            ell[i, j] = float(np.linalg.norm(d)) * z / obs.camera.f
            uzm[i, j] = mp[2] / mp_len
            sig[i, j] = math.sqrt(2.0) * sig_px * z / obs.camera.f
    out = np.full((n, nb), np.nan)
    length = np.full((n, nb), np.nan)
    for i in range(n):
        near = np.abs(t - t[i]) <= bs.window_s
        for j in chosen:
            ok = near & np.isfinite(ell[:, j])
            if ok.sum() < bs.min_samples:
                continue
            lj, uj, sj = ell[ok, j], uzm[ok, j], sig[ok, j]
            uz = uj[None, :] - _GRID[:, None]  # [grid, samples]
            c = np.clip(1.0 - uz * uz, 0.0, 1.0)
            root = np.sqrt(c)
            slope = L0[j] * np.abs(uz) / np.maximum(root, 0.2)  # d l / d uz
            var = sj[None, :] ** 2 + (slope * bs.noise) ** 2
            pl = 1.0 / (bs.sigma_length * L0[j]) ** 2
            L = (np.sum(lj * root / var, axis=1) + pl * L0[j]) / (np.sum(c / var, axis=1) + pl)
            cost = (np.sum((lj - L[:, None] * root) ** 2 / var, axis=1) + pl * (L - L0[j]) ** 2
                    + (_GRID / bs.sigma_bias) ** 2)
            best = int(np.argmin(cost))
            out[i, j], length[i, j] = float(_GRID[best]), float(L[best])
    return out, length


def arm_lengths(length: Float) -> tuple[float | None, float | None]:
    """The upper arm's and forearm's lengths from ``joint_estimate``'s per-window ``L``
    (``[T, len(LIMB_BONES)]``): the median over the frames and both sides (the skeleton's arms
    share one value each), None where no window gave one."""
    out: list[float | None] = []
    for bones in ((8, 10), (9, 11)):
        v = length[:, list(bones)].ravel()
        v = v[np.isfinite(v)]
        out.append(float(np.median(v)) if v.size else None)
    return out[0], out[1]
