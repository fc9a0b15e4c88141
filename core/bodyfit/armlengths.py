"""The arms' lengths from the image, causally: for the live fit (``BodyFitter``).

MediaPipe's world landmarks carry a depth error held for seconds; added in quadrature to a
bone's length it makes the world-landmark arms too long (the synthetic upper arm of 0.30 m is
learnt at 0.31-0.33), and a bone too long for its image is tilted out of the image plane by
``|uz| = sqrt(1 - (l / L)^2)`` (7 % of length on a bone in the plane: 21 deg of depth), which
the elbow angle reads. The image does not have that error. A bone's image extent back-projected
at its fitted depth,

    l_t = |p_b - p_a| z_t / f    (p: pixels; z: the bone's midpoint's fitted depth; f: focal length)

is its extent across the optical axis, ``L sqrt(1 - uz_t^2)``: a lower bound of its length
``L`` (plus the image noise), reached whenever the bone lies in the image plane. So over the
frames seen so far a high quantile of ``l_t`` estimates ``L``: a bone that crosses the image
plane now and then is read at its length, and a bone that never leaves foreshortening is read
short, never long (beyond the noise). The elbows prefer that error (a too-long bone must tilt;
a too-short one leaves an image residual), the hips do not (the synthetic side raise's hips
read worse with a shorter arm; docs/bodyfit.md, "The arms"). Both sides are pooled, as the
skeleton's lengths are (``core.bodyfit.skeleton.estimate_shape``); the fitted depth carries the
fit's own scale, so the length agrees with the image at the depth the fit puts the body.

The quantile of noisy samples sits above the bound by about ``z_q`` times the sample noise where
the bone is in the plane; the noise is estimated from the samples' own second differences from
frame to frame (``x_{t+1} - 2 x_t + x_{t-1}``: six times the noise's variance, none of a steady
motion; 1.4826 x their median absolute value / sqrt 6) and ``noise_gain`` of ``z_q`` times it is
taken off. Where the bone only nears the plane the quantile already sits below its length and
the correction makes it shorter still: the estimate errs short.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from statistics import NormalDist

import numpy as np
from numpy.typing import NDArray

from core.bodyfit.skeleton import MARKERS

__all__ = ["ARM_BONES", "DEFAULT_ARM_LENGTHS", "ArmLengthSettings", "ArmLengths", "image_extent"]

Float = NDArray[np.float64]
#: The arm bones (MediaPipe landmark indices, proximal first): upper arms right, left, forearms
#: right, left.
ARM_BONES: tuple[tuple[int, int], ...] = ((12, 14), (11, 13), (14, 16), (13, 15))
_M = {lm: i for i, (lm, _, _) in enumerate(MARKERS)}
_A = np.array([a for a, _ in ARM_BONES])
_B = np.array([b for _, b in ARM_BONES])
_MA = np.array([_M[a] for a, _ in ARM_BONES])
_MB = np.array([_M[b] for _, b in ARM_BONES])


@dataclass(frozen=True, slots=True)
class ArmLengthSettings:
    """How the arms' lengths are read from the image (``ArmLengths``)."""

    #: the quantile of the back-projected image extents taken as the length
    quantile: float = 0.9
    #: the least number of samples (both sides pooled) before a bone's length is given
    min_samples: int = 60
    #: the fraction of the quantile's noise excess (``z_q`` x the samples' noise) taken off
    noise_gain: float = 1.0
    #: the weight of the image's length against the world landmarks' (1: the image's alone)
    blend: float = 1.0
    #: the image's length is kept within these factors of the world landmarks' (a gross error
    #: of the 2D landmarks, or of the fitted depth, falls back to the world's)
    bounds: tuple[float, float] = (0.75, 1.33)


#: What ``BodyFitter`` uses by default: none, the world landmarks' arms. The image's improve the
#: synthetic elbows (11.7 -> 9.0 deg mean) and the development views' live mean holds (16.6 /
#: 14.5 -> 16.6 / 14.3), but the synthetic side raise's hip flexion at a 30 deg view is 0.3 deg
#: worse and the legs of the four takes 0.05 on average (docs/bodyfit.md, "The arms"); opt in
#: with ``BodyFitter(arm_lengths=ArmLengthSettings())``.
DEFAULT_ARM_LENGTHS: ArmLengthSettings | None = None


def image_extent(image: Float, visibility: Float, markers: Float, f: float,
                 min_visibility: float) -> Float:
    """Each of ``ARM_BONES``' image extent back-projected at its fitted depth ``[4]`` (metres;
    NaN where a landmark is missing or not visible): ``image [33, 2]`` pixels, ``markers [M, 3]``
    the fitted markers (camera frame, metres), ``f`` the focal length in pixels."""
    d = image[_B] - image[_A]
    z = 0.5 * (markers[_MA, 2] + markers[_MB, 2])
    out = np.hypot(d[:, 0], d[:, 1]) * z / f
    seen = (visibility[_A] >= min_visibility) & (visibility[_B] >= min_visibility) & (z > 0)
    return np.where(seen & np.isfinite(out), out, np.nan)


class ArmLengths:
    """The arms' lengths from the image over the last ``window`` frames (module docstring):
    ``add`` one fitted frame's extents, ``lengths`` reads the estimate."""

    def __init__(self, settings: ArmLengthSettings | None = None, *, window: int = 900) -> None:
        self.settings = settings or ArmLengthSettings()
        self._buf = np.full((window, len(ARM_BONES)), np.nan)
        self._n = 0
        self._zq = NormalDist().inv_cdf(self.settings.quantile)

    def add(self, extent: Float) -> None:
        """One frame's ``image_extent`` (NaN where a bone was not seen)."""
        self._buf[self._n % len(self._buf)] = extent
        self._n += 1

    def gap(self) -> None:
        """A frame without a fit: the frame-to-frame steps do not cross it."""
        self.add(np.full(len(ARM_BONES), np.nan))

    def lengths(self) -> tuple[float | None, float | None]:
        """The upper arm's and forearm's lengths (m), None for a bone with too few samples."""
        n = min(self._n, len(self._buf))
        start = self._n % len(self._buf) if self._n > len(self._buf) else 0
        buf = np.roll(self._buf[:n], -start, axis=0)  # oldest first
        s = self.settings
        out: list[float | None] = []
        for cols in ((0, 1), (2, 3)):
            v = buf[:, cols]
            ok = v[np.isfinite(v)]
            if ok.size < s.min_samples:
                out.append(None)
                continue
            steps = np.diff(v, 2, axis=0).ravel()  # white noise: variance 6 sigma^2; a steady motion: none
            steps = steps[np.isfinite(steps)]
            noise = 1.4826 * float(np.median(np.abs(steps))) / math.sqrt(6.0) if steps.size else 0.0
            k = min(ok.size - 1, round(s.quantile * (ok.size - 1)))
            out.append(float(np.partition(ok, k)[k]) - s.noise_gain * self._zq * noise)
        return out[0], out[1]

    def blended(self, upper_world: float, fore_world: float) -> tuple[float, float]:
        """The lengths the fit uses: the image's (``lengths``) blended with the world landmarks'
        by ``blend`` and kept within ``bounds`` of them; the world's where the image has none."""
        s = self.settings
        out = []
        for img, world in zip(self.lengths(), (upper_world, fore_world), strict=True):
            if img is None or not math.isfinite(img):
                out.append(world)
                continue
            img = min(max(img, s.bounds[0] * world), s.bounds[1] * world)
            out.append(s.blend * img + (1.0 - s.blend) * world)
        return out[0], out[1]
