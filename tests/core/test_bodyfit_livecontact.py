"""Ground contact in the live fit (``core.bodyfit.livecontact``; docs/bodyfit.md), on the
grounded synthetic takes of test_bodyfit_contact.py."""

from __future__ import annotations

import math

import numpy as np
import pytest

from core.bodyfit import BodyFitter, observation
from core.bodyfit.contact import DEFAULT_CONTACT, ContactSettings
from core.bodyfit.livecontact import LiveContact
from core.bodyfit.skeleton import MARKERS
from core.bodyfit.solver import Camera
from tests.core.fit_checks import angle_mae
from tests.core.test_bodyfit import ARMS, FPS, LEGS, SEEDS, H, W, _angles_through_table, _visibility
from tests.core.test_bodyfit_contact import _HEELS, UP, grounded


def live_error(motion: str, view_deg: float, seed: int, ground: bool, ramp: int | None = None) -> np.ndarray:
    """MAE per channel of the live fit of one grounded take (after 1 s), with or without contact
    (``ramp``: ``BodyFitter``'s ``ground_ramp``)."""
    images, worlds, truth, t, _, _ = grounded(motion, view_deg, seed)
    vis = _visibility()
    fitter = BodyFitter(ground=DEFAULT_CONTACT, ground_ramp=ramp) if ground else BodyFitter()
    fits = [fitter.fit(float(ti), observation(img, wld, vis, (W, H)))
            for ti, img, wld in zip(t, images, worlds, strict=True)]
    assert all(f.valid for f in fits[1:]), "a frame was lost"
    return angle_mae(fits, truth, t, int(FPS), _angles_through_table)


def test_on_a_grounded_squat_at_60_degrees_live_contact_improves_knee_and_hip() -> None:
    with_c = np.mean([live_error("squat", 60.0, s, True) for s in SEEDS], axis=0)
    without = np.mean([live_error("squat", 60.0, s, False) for s in SEEDS], axis=0)
    assert with_c[LEGS].mean() < without[LEGS].mean(), (with_c[LEGS].round(2), without[LEGS].round(2))


def test_live_contact_finds_stances_from_the_past_and_the_floor_from_finished_ones() -> None:
    """Fed the true markers of a grounded walk, the causal detector takes a foot as standing only
    where it stands, and the floor from the stances that ended lies where the feet are put down."""
    images, _, _, t, markers, stance = grounded("walk", 30.0, SEEDS[0])
    f = Camera.default(W, H).f
    live = LiveContact(ContactSettings())
    vis = np.ones(33)
    found = np.zeros((len(t), 2), dtype=bool)
    floors = []
    for i, ti in enumerate(t):
        tg = live.targets(float(ti), images[i], vis, float(markers[i, 0, 2]), f, 0.1, len(MARKERS))
        if tg is not None:
            for k, heel in enumerate(_HEELS):
                found[i, k] = bool(np.isfinite(tg[heel]).all())
        live.update(markers[i])
        floors.append(live.floor)
    standing = np.stack([stance == 0, stance == 1], axis=1)
    assert not found[:5].any(), "a stance taken before 5 frames of it were seen"
    wrong = found & ~standing
    assert wrong.mean() < 0.02, f"{wrong.mean():.1%} of the foot-frames held are swinging"
    assert (found & standing).sum() > 0.4 * standing.sum(), "most of each stance is missed"
    last = floors[-1]
    assert last is not None, "no floor after a walk's finished stances"
    n, d = last
    assert math.degrees(math.acos(float(n @ UP))) < 5.0, n.round(3)
    planted = markers[np.arange(len(t)), np.array(_HEELS)[stance]]  # the standing heel
    assert np.abs(planted @ n - d).max() < 0.05
    first = next(i for i, fl in enumerate(floors) if fl is not None)
    assert first > np.flatnonzero(np.diff(stance))[0], "a floor before any stance had ended"


def test_at_30_degrees_the_ramped_contact_improves_a_grounded_squats_legs_and_keeps_its_elbows() -> None:
    """Without the ramp, live contact makes this take worse (knee and hip 6.5 -> 7.0): a spot
    made of a stance's first frames carries their held depth error. Ramped in over 600 frames,
    the legs improve (6.5 -> 6.05) and the elbows stay where they were (16.77 -> 16.79)."""
    with_r = np.mean([live_error("squat", 30.0, s, True, ramp=600) for s in SEEDS], axis=0)
    without = np.mean([live_error("squat", 30.0, s, False) for s in SEEDS], axis=0)
    legs, arms = (with_r[LEGS].mean(), without[LEGS].mean()), (with_r[ARMS].mean(), without[ARMS].mean())
    assert legs[0] < legs[1] - 0.2, f"knee/hip (ramped, without): {np.round(legs, 2)}"
    assert arms[0] <= arms[1] + 0.1, f"elbows (ramped, without): {np.round(arms, 2)}"


def test_the_ramp_weakens_a_young_stance_in_proportion_to_its_length() -> None:
    """Fed the true markers of a grounded squat (both feet stand throughout), the contact sigma
    is ``sigma * ramp / n`` over a stance's first ``n`` recorded frames, then ``sigma``."""
    images, _, _, t, markers, _ = grounded("squat", 60.0, SEEDS[0])
    f, base, ramp = Camera.default(W, H).f, 0.02, 20
    live, plain = LiveContact(ContactSettings(), ramp_frames=ramp), LiveContact(ContactSettings())
    vis, seen = np.ones(33), []
    for i, ti in enumerate(t[:60]):
        for lc in (live, plain):
            lc.targets(float(ti), images[i], vis, float(markers[i, 0, 2]), f, 0.1, len(MARKERS))
        seen.append((live.sigma(base), plain.sigma(base), min((len(r) for r in live._run if r), default=0)))
        for lc in (live, plain):
            lc.update(markers[i])
    assert all(p == base for _, p, _ in seen), "without the ramp the sigma is the settings' own"
    held = [(s, n) for s, _, n in seen if n > 0]
    assert len(held) > 2 * ramp, "the feet were not held for the stance"
    for s, n in held:
        assert s == pytest.approx(base * max(1.0, ramp / n), rel=1e-9), (s, n)
