"""Ground contact for the causal (live) fit: ``core.bodyfit.contact`` from the frames seen so far.

The offline fit finds stances, the balance direction and the floor over the whole recording
(``core.bodyfit.contact``). Live, only the past exists, so the same steps run on it, with the
same constants (``ContactSettings``; none new):

1. *Contact now*: a foot stands in the current frame where its heel and toe image landmarks
   have moved slower than ``max_speed`` over the last ``speed_window`` seconds (the offline
   speed's span, ending now instead of centred) in this frame and the ``min_frames - 1`` before.
2. *The current stance's spot*: the medians of the foot's fitted heel and toe over the stance's
   frames fitted so far (a stance that starts within ``same_place`` of the foot's previous spot
   continues it, as offline). The points recorded are those of the frame's fit *before* its
   contact step (``BodyFitter`` takes the steps before its last without the contact term), so a
   target does not feed back into the spot it is made from: held at the spot of its own pulled
   fits, a foot kept its first frames' error for the whole stance.
3. *Up and the floor*: the mean direction from the standing feet to the centre of mass over the
   contact frames seen so far (``balance_up``), and ``fit_floor`` through the spots of the
   *finished* stances seen so far (a stance's spot is complete only when it ends), refitted
   whenever a stance ends and every ``min_frames`` frames of contact (the up direction moves);
   both over the last ``window`` frames only. Until a stance has ended there is no floor and a
   standing foot is only held still. The current stance is left out of the floor because a
   still body need not stand on one: a still figure with one foot plantarflexed (its toe below
   the other foot, tests/core/test_bodyfit_stick_figures.py) had that toe moved up onto a floor
   made from its own two feet.
4. *Targets*: a standing foot's heel and toe are pulled toward its spot moved along the rays onto
   the floor (``contact_targets``: a spot more than ``plane_tolerance`` above the floor gets
   none), or toward the spot as it is where no floor is known yet.
5. *Ramp* (opt-in, ``ramp_frames``): the contact term's sigma is ``sigma_contact_m`` times
   ``max(1, ramp_frames / n)``, ``n`` the frames the standing feet's spots are medians of (the
   shorter of two): a spot made of a stance's first frames carries that moment's held depth
   error, so it pulls weakly until the stance has lasted (docs/bodyfit.md, "Ground contact,
   live"). None: the full weight from a stance's first held frame.
"""

from __future__ import annotations

from collections import deque

import numpy as np
from numpy.typing import NDArray

from core.bodyfit.contact import (
    FOOT_MARKERS,
    ContactSettings,
    Spot,
    centre_of_mass,
    contact_targets,
    fit_floor,
)

__all__ = ["LiveContact"]


Float = NDArray[np.float64]
_FOOT_LANDMARKS = ((30, 32), (29, 31))


class LiveContact:
    """The causal contact state of one person stream (see the module docstring)."""

    def __init__(self, settings: ContactSettings, window: int = 900, ramp_frames: int | None = None) -> None:
        self.s = settings
        self.window = window
        self.ramp_frames = ramp_frames
        self.reset()

    def reset(self) -> None:
        """Forget everything (a new person, or a cut)."""
        self._frame = 0
        #: per frame seen: time, the feet's heel and toe image landmarks [2, 2, 2] (NaN unseen)
        self._t: deque[float] = deque()
        self._px: deque[Float] = deque()
        self._slow = [0, 0]  # frames in a row each foot has been slow
        #: per foot: the current stance's fitted heel and toe points, one [2, 3] per fitted frame,
        #: and the frame numbers (None: the foot is not standing)
        self._run: list[list[Float] | None] = [None, None]
        self._run_frames: list[list[int]] = [[], []]
        #: each foot's previous finished spot, with its points per frame and frame numbers
        self._last: list[tuple[Spot, list[Float], list[int]] | None] = [None, None]
        self._spots: deque[Spot] = deque()  # finished spots
        #: per contact frame: the unit direction from the standing feet to the centre of mass
        self._up: deque[tuple[int, Float]] = deque()
        self._up_sum: Float = np.zeros(3)
        self._floor: tuple[Float, float] | None = None
        self._since_floor = 0
        self._standing = [False, False]

    @property
    def floor(self) -> tuple[Float, float] | None:
        """The floor ``(n, d)`` as estimated so far (``n . x = d``, camera frame), or None."""
        return self._floor

    def targets(self, t: float, image: Float, visibility: Float, depth: float | None, focal: float,
                min_visibility: float, n_markers: int) -> Float | None:
        """This frame's contact targets ``[M, 3]`` (NaN where none) or None: call before the
        frame's solve, with its image landmarks ``[33, 2]`` and the last fitted depth (m)."""
        px = np.full((2, 2, 2), np.nan)
        for foot, lms in enumerate(_FOOT_LANDMARKS):
            for k, lm in enumerate(lms):
                if visibility[lm] >= min_visibility:
                    px[foot, k] = image[lm]
        self._t.append(t)
        self._px.append(px)
        while self._t and self._t[0] < t - self.s.speed_window - 1e-9:
            self._t.popleft()
            self._px.popleft()
        # the oldest frame within the window (at least one frame back)
        if len(self._t) < 2 or depth is None:
            speed = np.full(2, np.inf)
        else:
            dt = t - self._t[0]
            d = np.linalg.norm(px - self._px[0], axis=2).max(axis=1)  # [2] feet, the faster marker
            speed = np.where(np.isfinite(d), d / max(dt, 1e-9) * depth / focal, np.inf)
        out: Float | None = None
        for foot in (0, 1):
            if speed[foot] < self.s.max_speed:
                self._slow[foot] += 1
            else:
                self._slow[foot] = 0
            standing = self._slow[foot] >= self.s.min_frames
            if not standing and self._run[foot] is not None:
                self._end(foot)
            self._standing[foot] = standing
            if not standing:
                continue
            if self._run[foot] is None:
                self._run[foot] = []
                self._run_frames[foot] = []
            run = self._run[foot]
            assert run is not None
            pts = self._spot_points(foot)
            if pts is None:
                continue
            tg = self._target(foot, pts, n_markers)
            if np.isfinite(tg).any():
                out = tg if out is None else np.where(np.isfinite(out), out, tg)
        return out

    def sigma(self, sigma_contact_m: float) -> float:
        """This frame's contact sigma (m): ``sigma_contact_m`` ramped by the standing feet's
        stance length (the module docstring's step 5; call after ``targets``)."""
        if self.ramp_frames is None:
            return sigma_contact_m
        runs = [len(run) for foot, run in enumerate(self._run) if self._standing[foot] and run]
        n = min(runs) if runs else 1
        return sigma_contact_m * max(1.0, self.ramp_frames / n)

    def _target(self, foot: int, pts: Float, n_markers: int) -> Float:
        """``[M, 3]``: the spot's points moved onto the floor (``contact_targets``'s rules)."""
        spot = Spot(foot=foot, frames=np.zeros(1, dtype=np.int64), points=pts)
        out: Float = contact_targets([spot], self._floor, 1, n_markers, self.s)[0]
        return out

    def update(self, markers: Float | None) -> None:
        """After the frame's solve: its fitted markers ``[M, 3]`` (None where the fit failed)."""
        frame = self._frame
        self._frame += 1
        if markers is None:
            return
        feet = []
        for foot in (0, 1):
            run = self._run[foot]
            if not self._standing[foot] or run is None:
                continue
            heel, toe = FOOT_MARKERS[foot]
            pts = markers[[heel, toe]]
            if np.isfinite(pts).all():
                if not run:
                    self._continue(foot, pts)
                    run = self._run[foot]
                    assert run is not None
                run.append(pts)
                self._run_frames[foot].append(frame)
                if len(run) > self.window:  # a long stance's spot: its last ``window`` frames
                    del run[0]
                    del self._run_frames[foot][0]
                feet.append(pts.mean(axis=0))
        if feet:
            v = centre_of_mass(markers[None])[0] - np.mean(feet, axis=0)
            n = float(np.linalg.norm(v))
            if np.isfinite(v).all() and n > 1e-6:
                self._up.append((frame, v / n))
                self._up_sum = self._up_sum + v / n
            self._since_floor += 1
            if self._floor is None or self._since_floor >= self.s.min_frames:
                self._refit()
        while self._up and self._up[0][0] <= frame - self.window:
            self._up_sum = self._up_sum - self._up.popleft()[1]
        while self._spots and self._spots[0].frames[-1] <= frame - self.window:
            self._spots.popleft()

    def _spot_points(self, foot: int) -> Float | None:
        """The current stance's spot: the medians of its fitted points so far (with the foot's
        previous spot's frames where the stance continues it)."""
        run = self._run[foot]
        if not run:
            return None
        pts: Float = np.median(np.stack(run), axis=0)
        return pts

    def _end(self, foot: int) -> None:
        """The foot's stance ended: keep it as a finished spot (merged with the foot's previous
        one where both lie within ``same_place`` across the image) and refit the floor."""
        run, frames = self._run[foot], self._run_frames[foot]
        self._run[foot] = None
        self._run_frames[foot] = []
        if not run or len(run) < 2:
            return
        points: Float = np.median(np.stack(run), axis=0)
        spot = Spot(foot=foot, frames=np.asarray(frames, dtype=np.int64), points=points)
        self._spots.append(spot)
        self._last[foot] = (spot, run, frames)
        self._refit()

    def _continue(self, foot: int, pts: Float) -> None:
        """A stance starting within ``same_place`` (across the image) of the foot's previous
        spot continues it: landmark jitter interrupted it (``stance_spots``'s merge)."""
        last = self._last[foot]
        if last is None:
            return
        spot, run, frames = last
        za = spot.points[:, 2:].mean()
        lateral = float(np.max(np.linalg.norm(spot.points[:, :2] - pts[:, :2] * (za / pts[:, 2:]), axis=1)))
        if lateral >= self.s.same_place:
            return
        kept = [sp for sp in self._spots if sp is not spot]
        self._spots = deque(kept)
        self._last[foot] = None
        self._run[foot] = list(run)
        self._run_frames[foot] = list(frames)

    def _refit(self) -> None:
        self._since_floor = 0
        if not self.s.floor or not self._up:
            self._floor = None
            return
        spots = list(self._spots)
        if not spots:
            return
        u = self._up_sum
        norm = float(np.linalg.norm(u))
        if not norm > 1e-9:
            return
        up: Float = u / norm
        self._floor = fit_floor(spots, up, self.s)
