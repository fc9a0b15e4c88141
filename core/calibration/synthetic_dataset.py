"""A synthetic body model with a known ground-truth calibration table, for tests and benchmarks.

Nothing here is patient data. The body model ``SYNTH`` has the roles of SOMA under its own
segment names (``syn_pelvis``, ``syn_thigh_r``, ...), three segments no table reads, world up
``+y`` and a random rest pose (``rest_pose: from_stream``): at rest the body stands facing
``+z`` with the anatomical axes mediolateral ``M = +x``, anteroposterior ``A = +z`` and vertical
``V = +y``, but every segment frame is turned randomly against them (left and right segments
alike, so one set of axes and per-side signs serves both sides, as in the table format).

The truth table (``make_truth_table``) has the joints, channel names, roles and sides of
``calibrations/soma_gemx.json``. Per joint the axes ``e1, e2, e3`` are a random permutation
of the anatomical axes ``M, A, V`` in the parent frame (``long_axis_twist``: ``e1`` stays on
the bone's long axis), each with a random sign and tilted by up to ``max_tilt_deg``; a channel's
dominant weight (``±0.8..1.2``) sits on the component whose axis is the channel's anatomical
axis (flexion ``M``, adduction/inversion ``A``, rotation ``V``), cross weights are within
``±0.12``, offsets within ``±20`` degrees; per-side signs are random but mirror-consistent
(the left sign of an ``A`` or ``V`` channel is the opposite of the right one). Informational
channels are the raw component of their axis, as in the SOMA table; ``pelvis_rotation`` is
the travel-direction surrogate with a random sign and an offset within ``±5`` degrees.

The dataset (``make_synthetic_dataset``) writes, per trial, reference angle curves at
``reference_rate_hz`` as an OpenSim ``.mot`` (every third trial of a subject in radians,
``inDegrees=no``) and rotations at ``rate_hz`` generated through the subject's table's inverse
(``core.synthetic.pose_from_angles``) from the same curves at ``t + shift``: the reference must
be shifted by ``+shift`` to match, which is what ``core.calibration.trials.find_shift`` recovers. Each
segment's rotation gets independent noise ``exp([n]x)``, ``n ~ N(0, (noise_deg / sqrt 2)^2 I)``
per frame, so a joint's relative rotation carries about ``noise_deg`` per axis. Subjects differ
in their curves (amplitudes, offsets, cadence, squat depth) and in their table: the truth's
axes turned rigidly by up to ``subject_tilt_deg`` per joint and offsets moved by up to
``subject_offset_deg``. Recordings carry root positions: walking travels in a straight line
(no lateral sway) with the pelvis turned from it so that the truth's ``pelvis_rotation`` is
exact; in the other activities the root only moves vertically and the surrogate is undefined.
The reference ``pelvis_rotation`` is the lab-frame yaw (walking along the lab's ``+x``), the
translations ``pelvis_tx/ty/tz`` are in metres. Deterministic for a seed.
"""

from __future__ import annotations

import copy
import csv
import io
import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.interpolate import CubicSpline

from core.calibration.trials import TRANSLATIONS, TrialSpec
from core.io.motfile import write_mot
from core.io.recording import Recording, save_recording
from core.pelvis import relative_yaw_deg_array
from core.rotations import matrix_from_axis_angle, matrix_from_quaternion, matrix_from_rotvec, swing_twist
from core.synthetic import pose_from_angles
from core.tables import ChannelSpec, JointSpec, Skeleton, Table, load_table, parse_skeleton, parse_table

__all__ = [
    "BODY_MODEL",
    "SyntheticBody",
    "SyntheticDataset",
    "make_body",
    "make_synthetic_dataset",
    "make_truth_table",
    "truth_document",
]

Float = NDArray[np.float64]
Rng = np.random.Generator

BODY_MODEL = "SYNTH"
TRUTH_ID = "synth_truth"
ROLES: Mapping[str, str] = {
    "pelvis": "syn_pelvis", "chest": "syn_chest",
    "upper_leg_l": "syn_thigh_l", "upper_leg_r": "syn_thigh_r",
    "lower_leg_l": "syn_shank_l", "lower_leg_r": "syn_shank_r",
    "foot_l": "syn_foot_l", "foot_r": "syn_foot_r",
    "upper_arm_l": "syn_upperarm_l", "upper_arm_r": "syn_upperarm_r",
    "forearm_l": "syn_forearm_l", "forearm_r": "syn_forearm_r",
}
EXTRA_SEGMENTS = ("syn_head", "syn_hand_l", "syn_hand_r")
#: World directions of the anatomical axes at rest (standing, facing +z, up +y).
WORLD_AXES: Mapping[str, tuple[float, float, float]] = {"M": (1.0, 0.0, 0.0), "A": (0.0, 0.0, 1.0),
                                                        "V": (0.0, 1.0, 0.0)}
#: Anatomical axis of each channel's rotation.
CHANNEL_AXIS: Mapping[str, str] = {
    "pelvis_tilt": "M", "pelvis_list": "A",
    "hip_flexion": "M", "hip_adduction": "A", "hip_rotation": "V",
    "knee_angle": "M", "knee_c1": "A", "knee_c2": "V",
    "ankle_angle": "M", "subtalar_angle": "A", "ankle_c0": "V",
    "lumbar_extension": "M", "lumbar_bending": "A", "lumbar_rotation": "V",
    "arm_flex": "M", "arm_add": "A", "arm_rot": "V",
    "elbow_flex": "M", "elbow_c0": "V", "elbow_c1": "A",
}
#: The child bone's long axis at rest (the twist axis when ``long_axis_twist``).
LONG_AXIS: Mapping[str, str] = {"ankle": "A"}
#: Rough clinical range of each channel (degrees) over all activities; keeps the components
#: of the truth table below 150 degrees so no component comes near a half-turn.
_RANGES: Mapping[str, tuple[float, float]] = {
    "knee_angle": (0.0, 120.0), "hip_flexion": (-20.0, 100.0), "ankle_angle": (-20.0, 25.0),
    "arm_flex": (-30.0, 90.0), "elbow_flex": (5.0, 45.0),
}
_MAX_COMPONENT_DEG = 150.0


# -- the body model and its truth table ------------------------------------------------------


@dataclass(frozen=True, slots=True, eq=False)  # holds arrays: compared by identity
class SyntheticBody:
    """The SYNTH skeleton, a recording's segment layout and the rest pose ``rest [J, 3, 3]``
    (world rotations, seg2world, in ``segments`` order)."""

    skeleton: Skeleton
    segments: tuple[str, ...]
    rest: Float

    def index(self, name: str) -> int:
        return self.segments.index(name)


def _rng(seed: int, *stream: int) -> Rng:
    """An independent generator per purpose, so one stream's draws do not move another's."""
    return np.random.default_rng([seed, *stream])


def make_body(*, seed: int = 0) -> SyntheticBody:
    """The SYNTH body model for ``seed``: random segment frames, left equal to right at rest."""
    rng = _rng(seed, 0)
    names = sorted({*ROLES.values(), *EXTRA_SEGMENTS})
    q = rng.normal(size=(len(names), 4))
    rest_of = dict(zip(names, matrix_from_quaternion(q / np.linalg.norm(q, axis=1, keepdims=True)),
                       strict=True))
    for name in names:  # one set of axes serves both sides: same frame orientation at rest
        if name.endswith("_l"):
            rest_of[name] = rest_of[name[:-2] + "_r"]
    segments = tuple(names[i] for i in rng.permutation(len(names)))  # not in role order
    rest = np.stack([rest_of[n] for n in segments])
    forward = rest_of[ROLES["pelvis"]].T @ np.array(WORLD_AXES["A"])
    skeleton = parse_skeleton({
        "format": "skeleton", "format_version": 1, "body_model": BODY_MODEL,
        "description": ("Synthetic body model of core.calibration.synthetic_dataset "
                        "(tests and benchmarks only)."),
        "source": f"core.calibration.synthetic_dataset.make_body(seed={seed})",
        "up": list(WORLD_AXES["V"]), "pelvis_forward": forward.tolist(), "rest_pose": "from_stream",
        "roles": dict(ROLES),
    }, doc=f"{BODY_MODEL} skeleton")
    return SyntheticBody(skeleton, segments, rest)


def _tilt(v: Float, max_deg: float, rng: Rng) -> Float:
    """``v`` turned by a random angle in ``[0, max_deg]`` towards a random perpendicular."""
    r = rng.normal(size=3)
    r -= (r @ v) * v
    r /= np.linalg.norm(r)
    a = math.radians(rng.uniform(0.0, max_deg))
    out: Float = math.cos(a) * v + math.sin(a) * r
    return out


def _rounded(v: Float) -> list[float]:
    return [round(float(x), 6) for x in v / np.linalg.norm(v)]


def truth_document(*, seed: int = 0, max_tilt_deg: float = 8.0, long_axis_twist: bool = False,
                   body: SyntheticBody | None = None) -> dict[str, Any]:
    """The truth table as a JSON document (``core.tables.parse_table`` format).

    ``long_axis_twist``: keep ``e1`` on the child bone's long axis (the paper's phase-1
    assumption) and permute only ``e2``/``e3``; by default all three axes are permuted.
    """
    body = body or make_body(seed=seed)
    rng = _rng(seed, 1)
    template = load_table("soma_gemx")
    synth_name = {soma: ROLES[role] for role, soma in template.skeleton.roles.items()}
    joints = []
    for joint in template.joints:
        sides = [str(s) for s in joint.sides if s is not None]

        def per_side(names: Mapping[Any, str | None]) -> Any:
            mapped = {s: None if n is None else synth_name[n] for s, n in names.items()}
            values = list(mapped.values())
            return values[0] if len(set(values)) == 1 else {str(s): n for s, n in mapped.items()}

        frame = joint.parent[joint.sides[0]] or joint.child[joint.sides[0]]  # root: own rest frame
        R_frame = body.rest[body.index(synth_name[frame])]
        anat = {k: R_frame.T @ np.array(v) for k, v in WORLD_AXES.items()}
        long_axis = LONG_AXIS.get(joint.name, "V")
        if long_axis_twist:
            others = [k for k in ("M", "A", "V") if k != long_axis]
            order = [long_axis, *(others[i] for i in rng.permutation(2))]
        else:
            order = [("M", "A", "V")[i] for i in rng.permutation(3)]
        axes = [_tilt(anat[k] * rng.choice([-1.0, 1.0]), max_tilt_deg, rng) for k in order]
        component = {k: i for i, k in enumerate(order)}
        chans = [c for c in joint.channels if c.source == "components"]
        for _ in range(100):
            docs = [_channel_doc(c, component[CHANNEL_AXIS[c.name]], sides, rng) for c in chans]
            A = np.array([d["weights"] for d in docs])
            if len(docs) < 3 or np.linalg.cond(A) < 4.0:
                break
        else:  # pragma: no cover - the cross weights are small, a few draws always suffice
            raise RuntimeError(f"joint {joint.name}: no well-conditioned weights drawn")
        by_name = {d["name"]: d for d in docs}
        docs = [by_name.get(c.name) or _yaw_doc(c, component["V"], rng) for c in joint.channels]
        jdoc: dict[str, Any] = {"name": joint.name}
        if sides:
            jdoc["sides"] = ["r", "l"]
        jdoc.update(parent=per_side(joint.parent), child=per_side(joint.child),
                    e1=_rounded(axes[0]), e2=_rounded(axes[1]), e3=_rounded(axes[2]), channels=docs,
                    notes=f"anatomical axes (e1, e2, e3) = {tuple(order)}")
        joints.append(jdoc)
    return {
        "format": "clinical-angle-table", "format_version": 1, "id": TRUTH_ID, "version": "1",
        "title": f"Ground truth of the synthetic {BODY_MODEL} body model (seed {seed})",
        "body_model": BODY_MODEL, "estimator": "synthetic", "status": "uncalibrated",
        "provenance": {
            "source": (f"core.calibration.synthetic_dataset.make_truth_table(seed={seed}, "
                       f"max_tilt_deg={max_tilt_deg}, "
                      f"long_axis_twist={long_axis_twist})"),
            "assumptions": ["synthetic ground truth for tests and benchmarks; no patient data",
                            "pelvis_rotation: the travel-direction surrogate; recordings walk in a "
                            "straight line without lateral sway of the root"],
        },
        "joints": joints,
    }


def _channel_doc(ch: ChannelSpec, comp: int, sides: Sequence[str], rng: Rng) -> dict[str, Any]:
    """A channel of the truth: dominant weight on ``comp``, small cross terms, random signs."""
    out: dict[str, Any] = {"name": ch.name, "label": ch.label, "role": ch.role, "component": comp}
    if ch.role == "informational":  # the raw component, like the SOMA table's
        weights = [0.0, 0.0, 0.0]
        weights[comp] = 1.0
        out.update(weights=weights, offset_deg=0.0, sign=1 if not sides else {"r": 1, "l": 1})
    else:
        lo, hi = _RANGES.get(ch.name, (-20.0, 20.0))
        while True:
            w = rng.uniform(-0.12, 0.12, 3)
            w[comp] = rng.choice([-1.0, 1.0]) * rng.uniform(0.8, 1.2)
            offset = rng.uniform(-20.0, 20.0)
            if max(abs(lo - offset), abs(hi - offset)) / abs(w[comp]) < _MAX_COMPONENT_DEG * 0.9:
                break
        sign = int(rng.choice([-1, 1]))
        mirror = 1 if CHANNEL_AXIS[ch.name] == "M" else -1
        out.update(weights=[round(float(x), 4) for x in w], offset_deg=round(float(offset), 3),
                   sign=sign if not sides else {"r": sign, "l": sign * mirror})
    out["positive"] = ch.positive
    if ch.regime is not None:
        out["regime"] = ch.regime
    return out


def _yaw_doc(ch: ChannelSpec, comp: int, rng: Rng) -> dict[str, Any]:
    """The travel-direction surrogate: ``theta = s * yaw + delta``, random sign and offset."""
    return {"name": ch.name, "label": ch.label, "role": ch.role, "source": "travel_yaw", "component": comp,
            "offset_deg": round(float(rng.uniform(-5.0, 5.0)), 3), "sign": int(rng.choice([-1, 1])),
            "positive": ch.positive}


def make_truth_table(*, seed: int = 0, max_tilt_deg: float = 8.0,
                     long_axis_twist: bool = False) -> tuple[Table, Skeleton]:
    """The ground-truth table and the SYNTH skeleton for ``seed`` (module docstring)."""
    body = make_body(seed=seed)
    doc = truth_document(seed=seed, max_tilt_deg=max_tilt_deg, long_axis_twist=long_axis_twist, body=body)
    return parse_table(doc, doc=f"{TRUTH_ID}.json", skeleton=body.skeleton), body.skeleton


def _subject_document(truth: dict[str, Any], subject: str, tilt_deg: float, offset_deg: float,
                      rng: Rng) -> dict[str, Any]:
    """The truth with each joint's axes turned rigidly by up to ``tilt_deg`` and clinical
    offsets moved by up to ``offset_deg``: one subject's body-model idiosyncrasy."""
    doc = copy.deepcopy(truth)
    doc["id"] = f"{TRUTH_ID}_{subject.lower()}"
    doc["title"] = f"{truth['title']}, subject {subject}"
    for joint in doc["joints"]:
        axis = rng.normal(size=3)
        turn = matrix_from_axis_angle(axis / np.linalg.norm(axis), math.radians(rng.uniform(0, tilt_deg)))
        if tilt_deg > 0:
            for key in ("e1", "e2", "e3"):
                joint[key] = _rounded(turn @ np.array(joint[key]))
        for ch in joint["channels"]:
            if ch["role"] == "clinical":
                ch["offset_deg"] = round(ch["offset_deg"] + rng.uniform(-offset_deg, offset_deg), 3)
    return doc


# -- reference curves ------------------------------------------------------------------------

#: Gait-cycle knots (phase from right heel strike, degrees), periodic; OpenSim sign conventions.
_GAIT_KNOTS: Mapping[str, tuple[tuple[float, ...], tuple[float, ...]]] = {
    "knee_angle": ((0, .15, .4, .6, .72, .85, 1), (5, 16, 4, 34, 55, 31, 5)),
    "hip_flexion": ((0, .1, .3, .5, .6, .75, .87, 1), (28, 26, 9, -11, -5, 20, 31, 28)),
    "ankle_angle": ((0, .08, .3, .45, .6, .7, .85, 1), (0, -5, 5, 10, -15, -5, 2, 0)),
    "hip_adduction": ((0, .15, .45, .65, .85, 1), (2, 7, 2, -6, -2, 2)),
    "hip_rotation": ((0, .2, .5, .75, 1), (2, 5, -2, -5, 2)),
    "subtalar_angle": ((0, .1, .5, .65, .85, 1), (2, -4, 0, 6, 3, 2)),
    "pelvis_tilt": ((0, .25, .5, .75, 1), (-1, 1.5, -1, 1.5, -1)),
    "pelvis_list": ((0, .15, .5, .65, 1), (0, 4, 0, -4, 0)),
    "pelvis_rotation": ((0, .25, .5, .75, 1), (4, 0, -4, 0, 4)),
    "lumbar_extension": ((0, .25, .5, .75, 1), (-4, -2, -4, -2, -4)),
    "lumbar_bending": ((0, .25, .5, .75, 1), (0, -3, 0, 3, 0)),
    "lumbar_rotation": ((0, .25, .5, .75, 1), (-4, 0, 4, 0, -4)),
    "arm_flex": ((0, .25, .5, .75, 1), (-12, 0, 14, 2, -12)),
    "arm_add": ((0, .5, 1), (-9, -7, -9)),
    "arm_rot": ((0, .25, .5, .75, 1), (4, 7, 10, 7, 4)),
    "elbow_flex": ((0, .25, .5, .75, 1), (16, 22, 32, 24, 16)),
}


def _spline(name: str) -> tuple[CubicSpline, float]:
    x, y = _GAIT_KNOTS[name]
    spline = CubicSpline(np.array(x), np.array(y, dtype=np.float64), bc_type="periodic")
    return spline, float(np.mean(spline(np.linspace(0, 1, 400, endpoint=False))))


#: Per gait channel: the periodic spline of one cycle and its mean over the cycle.
_GAIT = {name: _spline(name) for name in _GAIT_KNOTS}


#: Squats: (standing, bottom) value per channel; sit-to-stand: (standing, seated, lean) values.
_SQUAT: Mapping[str, tuple[float, float]] = {
    "knee_angle": (5, 110), "hip_flexion": (5, 95), "ankle_angle": (2, 24), "hip_adduction": (-2, -8),
    "hip_rotation": (0, -8), "subtalar_angle": (1, 4), "pelvis_tilt": (0, -11), "pelvis_list": (0, 0),
    "lumbar_extension": (-3, -13), "lumbar_bending": (0, 0), "lumbar_rotation": (0, 0),
    "arm_flex": (10, 80), "arm_add": (-10, -5), "arm_rot": (5, 15), "elbow_flex": (10, 30),
    "pelvis_rotation": (0, 0),
}
_STS: Mapping[str, tuple[float, float, float]] = {
    "knee_angle": (5, 90, 0), "hip_flexion": (5, 80, 14), "ankle_angle": (2, 12, 7),
    "hip_adduction": (-2, 0, 0), "hip_rotation": (0, -3, 0), "subtalar_angle": (1, 2, 0),
    "pelvis_tilt": (0, -4, -8), "pelvis_list": (0, 0, 0), "lumbar_extension": (-3, -3, -10),
    "lumbar_bending": (0, 0, 0), "lumbar_rotation": (0, 0, 0), "arm_flex": (10, 12, 35),
    "arm_add": (-10, -8, -8), "arm_rot": (5, 5, 8), "elbow_flex": (12, 15, 25), "pelvis_rotation": (0, 0, 0),
}
#: Informational channels: the raw components of the SYNTH model, coupled to the joint's
#: flexion (centre in degrees) plus a slow wander.
_COUPLED: Mapping[str, tuple[str, float]] = {
    "knee_c1": ("knee_angle", 30.0), "knee_c2": ("knee_angle", 30.0), "ankle_c0": ("ankle_angle", 0.0),
    "elbow_c0": ("elbow_flex", 20.0), "elbow_c1": ("elbow_flex", 20.0),
}


def _raised(x: Float) -> Float:
    """0 -> 1 over ``x`` in [0, 1] as ``(1 - cos(pi x)) / 2``, clamped outside."""
    out: Float = 0.5 * (1.0 - np.cos(np.pi * np.clip(x, 0.0, 1.0)))
    return out


@dataclass(frozen=True, slots=True)
class _Params:
    """Everything a trial's curves depend on; the curves are pure functions of time."""

    activity: str
    period_s: float
    phase0: float
    depth: float
    amp: Mapping[str, float]  # per base channel name
    offset: Mapping[str, float]  # per full channel name (side asymmetry included)
    wander: Mapping[str, tuple[float, float, float]]  # (amplitude deg, frequency Hz, phase rad)
    coupling: Mapping[str, float]
    heading_deg: float  # camera frame: the direction of travel (walking) or of facing
    speed_m_s: float
    jitter: tuple[float, float, float, float]  # phase jitter amp (cycles), freq; modulation amp, freq


def _subject_params(rng: Rng) -> dict[str, Any]:
    names = [*_GAIT_KNOTS, *_COUPLED]
    return {
        "amp": {n: float(rng.uniform(0.9, 1.1)) for n in names},
        "offset": {n: float(rng.uniform(-2.0, 2.0)) for n in names},
        "stride_s": float(rng.uniform(1.0, 1.18)),
        "squat_s": float(rng.uniform(2.8, 4.0)),
        "sts_s": float(rng.uniform(4.0, 6.0)),
        "depth": float(rng.uniform(0.72, 0.95)),
        "speed": float(rng.uniform(1.1, 1.4)),
    }


def _trial_params(activity: str, subject: Mapping[str, Any], channels: Sequence[str], rng: Rng) -> _Params:
    period = {"walking": subject["stride_s"], "squats": subject["squat_s"],
              "sit_to_stand": subject["sts_s"]}.get(activity)
    if period is None:
        raise ValueError(f"activity {activity!r}: expected one of walking, squats, sit_to_stand")
    offset = {}
    for name in channels:
        base = name[:-2] if name[-2:] in ("_r", "_l") else name
        offset[name] = subject["offset"].get(base, 0.0) + float(rng.uniform(-1.0, 1.0))
    small = 0.4 if activity == "walking" else 1.5
    return _Params(
        activity=activity, period_s=period * float(rng.uniform(0.97, 1.03)),
        phase0=float(rng.uniform(0, 1)), depth=subject["depth"] * float(rng.uniform(0.95, 1.0)),
        amp={k: v * float(rng.uniform(0.95, 1.05)) for k, v in subject["amp"].items()},
        offset=offset,
        wander={n: (small * float(rng.uniform(0.5, 1.0)), float(rng.uniform(0.1, 0.4)),
                    float(rng.uniform(0, 2 * np.pi))) for n in (*channels, "pelvis_rotation")},
        coupling={n: float(rng.uniform(-0.08, 0.08)) for n in _COUPLED},
        heading_deg=float(rng.uniform(-180, 180)), speed_m_s=subject["speed"],
        jitter=(0.015, float(rng.uniform(0.1, 0.2)), 0.04, float(rng.uniform(0.15, 0.3))),
    )


def _curves(p: _Params, channels: Sequence[str], t: Float) -> dict[str, Float]:
    """Every channel (degrees), ``pelvis_rotation`` (the lab-frame yaw, degrees; the lab's
    walking direction is ``+x``) and the pelvis translations (metres) of the trial at times
    ``t`` (seconds)."""
    ja, jf, ma, mf = p.jitter
    cycles = t / p.period_s + p.phase0 + ja * np.sin(2 * np.pi * jf * t)
    modulation = 1.0 + ma * np.sin(2 * np.pi * mf * t + 1.0)
    out: dict[str, Float] = {}

    def wander(name: str) -> Float:
        a, f, ph = p.wander.get(name, (0.0, 0.0, 0.0))
        out_w: Float = a * np.sin(2 * np.pi * f * t + ph)
        return out_w

    profile: Callable[[str, str], Float]
    if p.activity == "walking":
        def profile(base: str, side: str) -> Float:
            spline, mean = _GAIT[base]
            shape = spline(np.mod(cycles + (0.5 if side == "l" else 0.0), 1.0)) - mean
            out_p: Float = mean + p.amp[base] * modulation * shape
            return out_p
    elif p.activity == "squats":
        h = 0.3
        frac = np.mod(cycles, 1.0)
        s = np.where(frac < h, 0.0, 0.5 * (1.0 - np.cos(2 * np.pi * (frac - h) / (1.0 - h))))
        depth = p.depth * modulation

        def profile(base: str, side: str) -> Float:
            stand, bottom = _SQUAT[base]
            gain = 1.0 if base in ("knee_angle", "hip_flexion", "ankle_angle") else p.amp[base]
            return stand + gain * (bottom - stand) * depth * s
    else:
        frac = np.mod(cycles, 1.0)
        standing = np.where(frac < 0.6, _raised((frac - 0.15) / 0.2), 1.0 - _raised((frac - 0.6) / 0.25))
        lean = sum(np.cos(np.pi * np.clip((frac - c) / 0.12, -0.5, 0.5)) ** 2 for c in (0.2, 0.8))
        seat = 0.75 + 0.3 * p.depth  # seat height: deeper squatters sit lower

        def profile(base: str, side: str) -> Float:
            stand, seated, lean_v = _STS[base]
            return stand + seat * ((seated - stand) * (1.0 - standing) + lean_v * lean)

    for name in channels:
        base, side = (name[:-2], name[-1]) if name[-2:] in ("_r", "_l") else (name, "")
        if base in _COUPLED:
            continue
        out[name] = profile(base, side) + p.offset.get(name, 0.0) + wander(name)
    for name in channels:
        base, side = (name[:-2], name[-1]) if name[-2:] in ("_r", "_l") else (name, "")
        if base in _COUPLED:
            main, centre = _COUPLED[base]
            out[name] = p.coupling[base] * (out[f"{main}_{side}"] - centre) + 2.0 * wander(name)
    out["pelvis_rotation"] = profile("pelvis_rotation", "") + wander("pelvis_rotation")
    phase = 2 * np.pi * cycles
    if p.activity == "walking":
        out["pelvis_tx"] = p.speed_m_s * t
        out["pelvis_ty"] = 0.93 + 0.02 * np.cos(2 * phase)
        out["pelvis_tz"] = 0.02 * np.sin(phase)
    else:
        low = (out["knee_angle_r"] + out["knee_angle_l"]) / 2.0
        out["pelvis_tx"] = 0.002 * low
        out["pelvis_ty"] = 0.95 - 0.004 * low
        out["pelvis_tz"] = np.zeros_like(t)
    return out


# -- generation ------------------------------------------------------------------------------


def _heading_and_root(table: Table, skeleton: Skeleton, p: _Params, cur: Mapping[str, Float],
                      pelvis_motion: Float) -> tuple[Float, Float]:
    """Pelvis heading ``[T]`` (degrees about up, camera frame) and root positions ``[T, 3]``
    (metres): walking, the root travels along ``p.heading_deg`` by ``pelvis_tx`` at height
    ``pelvis_ty`` (no lateral sway); otherwise it only moves vertically, so the surrogate is
    undefined there (below the minimum walking speed). The pelvis is turned from the travel
    direction by the yaw that gives the table's ``pelvis_rotation``: ``yaw = s (theta - delta)``,
    less the turn of the horizontal forward axis that the heading-free ``pelvis_motion``
    (``[T, 3, 3]`` world rotations at heading 0) already gives, so the surrogate is exact."""
    up = np.asarray(skeleton.up)
    yaw = next((c for j in table.joints for c in j.channels if c.source == "travel_yaw"), None)
    rel = np.zeros_like(cur["pelvis_tx"]) if yaw is None else \
        yaw.sign[None] * (cur["pelvis_rotation"] - yaw.offset_deg)
    direction = matrix_from_axis_angle(up, math.radians(p.heading_deg)) @ np.array(WORLD_AXES["A"])
    travel = cur["pelvis_tx"] if p.activity == "walking" else np.zeros_like(cur["pelvis_tx"])
    root: Float = travel[:, None] * direction + cur["pelvis_ty"][:, None] * up
    forward = pelvis_motion @ np.asarray(skeleton.pelvis_forward)
    along = np.broadcast_to(np.array(WORLD_AXES["A"]), forward.shape)
    turned = relative_yaw_deg_array(forward, along, (float(up[0]), float(up[1]), float(up[2])), 0.0)
    heading: Float = p.heading_deg + rel - turned
    return heading, root


def _pelvis_rotvec_deg(table: Table, skeleton: Skeleton, rest_pelvis: Float,
                       targets: Mapping[str, Float], T: int) -> Float:
    """The heading-free pelvis rotation vector ``[T, 3]`` (degrees, rest pelvis frame,
    perpendicular to up) whose table channels equal ``targets``: Newton on the two
    in-plane coordinates, vectorised over frames."""
    joint: JointSpec = next(j for j in table.joints if j.is_root)
    chans = [c for c in joint.channels if c.source == "components"]
    if len(chans) != 2:
        raise ValueError(f"joint {joint.name}: expected 2 heading-free channels, got {len(chans)}")
    up = rest_pelvis.T @ np.asarray(skeleton.up)
    p = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    p /= np.linalg.norm(p)
    basis = np.stack([p, np.cross(up, p)])  # [2, 3]
    e1, e23 = np.asarray(joint.e1), np.stack([np.asarray(joint.e2), np.asarray(joint.e3)], axis=-1)
    W = np.array([c.sign[None] * np.asarray(c.weights) for c in chans])  # [2, 3]
    delta = np.array([c.offset_deg for c in chans])
    goal = np.stack([np.asarray(targets.get(c.name, np.zeros(T)), dtype=np.float64) for c in chans], -1)

    def theta(x: Float) -> Float:
        twist, swing = swing_twist(matrix_from_rotvec(np.radians(x @ basis)), e1)
        comps = np.degrees(np.concatenate([twist[..., None], swing @ e23], axis=-1))
        out: Float = comps @ W.T + delta
        return out

    x = np.zeros((T, 2))
    h = 1e-4
    for _ in range(20):
        F = theta(x) - goal
        if np.abs(F).max(initial=0.0) < 1e-9:
            break
        J = np.stack([(theta(x + h * d) - theta(x - h * d)) / (2 * h) for d in np.eye(2)], axis=-1)
        x = x - np.linalg.solve(J, F[..., None])[..., 0]
    else:  # pragma: no cover - the map is nearly linear at pelvis amplitudes
        raise RuntimeError("pelvis: Newton iteration did not converge")
    out: Float = x @ basis
    return out


@dataclass(frozen=True, eq=False)
class SyntheticDataset:
    """A generated dataset on disk and its ground truth.

    ``truth``: the table the cohort was generated from (subjects deviate from it as
    ``subject_tables`` say); ``shifts[trial id]``: the true shift (seconds) to apply to the
    reference, ``reference(t + shift)`` matching the recording at ``t``.
    """

    directory: Path
    manifest: Path
    truth: Table
    skeleton: Skeleton
    shifts: Mapping[str, float]
    trials: tuple[TrialSpec, ...]
    subject_tables: Mapping[str, Table]
    body: SyntheticBody
    noise_deg: float


def make_synthetic_dataset(
    directory: str | Path,
    *,
    subjects: int = 9,
    trials_per_subject: int = 10,
    duration_s: float = 20.0,
    rate_hz: float = 60.0,
    reference_rate_hz: float = 100.0,
    noise_deg: float = 1.0,
    max_shift_s: float = 0.1,
    seed: int = 0,
    activities: Sequence[str] = ("walking", "squats", "sit_to_stand"),
    max_tilt_deg: float = 8.0,
    long_axis_twist: bool = False,
    subject_tilt_deg: float = 1.0,
    subject_offset_deg: float = 1.0,
    float32: bool = True,
) -> SyntheticDataset:
    """Write a synthetic cohort under ``directory`` (module docstring) and return its truth.

    Files: ``manifest.csv`` (relative paths), ``S01/S01_walking1.npz`` + ``.mot`` per trial,
    ``truth.json`` and ``skeleton.json`` (load with ``core.tables.load_skeleton`` and
    ``load_table(path, skeleton=...)``), ``dataset.json`` (parameters and true shifts).
    Trial ``j`` of a subject is ``activities[j % len(activities)]``; every third one (j = 2,
    5, ...) is written in radians. ``float32`` halves the recordings' size.
    """
    if subjects < 1 or trials_per_subject < 1 or not activities:
        raise ValueError("expected at least one subject, one trial per subject and one activity")
    for name, value in (("duration_s", duration_s), ("rate_hz", rate_hz),
                        ("reference_rate_hz", reference_rate_hz)):
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{name}: expected a positive number, got {value!r}")
    if not (noise_deg >= 0 and max_shift_s >= 0):
        raise ValueError(f"noise_deg and max_shift_s: expected >= 0, got {noise_deg!r}, {max_shift_s!r}")
    root = Path(directory)
    root.mkdir(parents=True, exist_ok=True)
    body = make_body(seed=seed)
    truth_doc = truth_document(seed=seed, max_tilt_deg=max_tilt_deg, long_axis_twist=long_axis_twist,
                               body=body)
    truth = parse_table(truth_doc, doc=f"{TRUTH_ID}.json", skeleton=body.skeleton)
    channels = [c.name for c in truth.channels]
    clinical = [c.name for c in truth.channels if c.role == "clinical"]
    pelvis_names = [c.name for j in truth.joints if j.is_root for c in j.channels]  # tilt, list, rotation
    columns = [*pelvis_names, "pelvis_tx", "pelvis_ty", "pelvis_tz",
               *(c for c in clinical if c not in pelvis_names)]
    pelvis_rest = body.rest[body.index(ROLES["pelvis"])]
    t_rec = np.arange(round(duration_s * rate_hz)) / rate_hz
    t_ref = np.arange(round(duration_s * reference_rate_hz) + 1) / reference_rate_hz
    shifts: dict[str, float] = {}
    specs: list[TrialSpec] = []
    subject_tables: dict[str, Table] = {}
    rows = []
    for si in range(subjects):
        subject = f"S{si + 1:02d}"
        srng = _rng(seed, 2, si)
        sdoc = _subject_document(truth_doc, subject, subject_tilt_deg, subject_offset_deg, srng)
        table = parse_table(sdoc, doc=f"{sdoc['id']}.json", skeleton=body.skeleton)
        subject_tables[subject] = table
        sparams = _subject_params(srng)
        (root / subject).mkdir(exist_ok=True)
        counts: dict[str, int] = {}
        for j in range(trials_per_subject):
            activity = activities[j % len(activities)]
            counts[activity] = counts.get(activity, 0) + 1
            tid = f"{subject}_{activity}{counts[activity]}"
            trng = _rng(seed, 3, si, j)
            params = _trial_params(activity, sparams, channels, trng)
            shift = float(trng.uniform(-max_shift_s, max_shift_s))
            ref = _curves(params, channels, t_ref)
            cur = _curves(params, channels, t_rec + shift)
            rotvec = _pelvis_rotvec_deg(table, body.skeleton, pelvis_rest, cur, len(t_rec))
            still = pelvis_rest @ matrix_from_rotvec(np.radians(rotvec))  # as pose_from_angles, heading 0
            heading, root_pos = _heading_and_root(table, body.skeleton, params, cur, still)
            R = pose_from_angles(table, {n: cur[n] for n in channels}, segments=body.segments,
                                 rest=body.rest, heading_deg=heading, pelvis_tilt_rotvec_deg=rotvec)
            if noise_deg > 0:
                n = trng.normal(0.0, math.radians(noise_deg) / math.sqrt(2.0), size=(*R.shape[:2], 3))
                R = R @ matrix_from_rotvec(n)
            rec_path, ref_path = f"{subject}/{tid}.npz", f"{subject}/{tid}.mot"
            save_recording(root / rec_path, Recording(
                R=R, t=t_rec, segments=body.segments, root=root_pos, rest=body.rest, body_model=BODY_MODEL,
                table=TRUTH_ID, source=f"core.calibration.synthetic_dataset seed={seed} trial={tid}"),
                float32=float32)
            data = np.stack([ref[c] for c in columns], axis=-1)
            radians = j % 3 == 2
            if radians:
                rot = [c not in TRANSLATIONS for c in columns]
                data[:, rot] = np.radians(data[:, rot])
            write_mot(root / ref_path, t_ref, data, columns)
            if radians:  # write_mot always says degrees
                text = (root / ref_path).read_text(encoding="utf-8")
                (root / ref_path).write_text(text.replace("\ninDegrees=yes\n", "\ninDegrees=no\n", 1),
                                             encoding="utf-8")
            shifts[tid] = shift
            specs.append(TrialSpec(id=tid, subject=subject, recording=(root / rec_path).resolve(),
                                   reference=(root / ref_path).resolve(), activity=activity))
            rows.append([tid, subject, activity, "", rec_path, ref_path])
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["trial", "subject", "activity", "camera", "recording", "reference"])
    writer.writerows(rows)
    manifest = root / "manifest.csv"
    manifest.write_text(buf.getvalue(), encoding="utf-8")
    (root / "truth.json").write_text(json.dumps(truth_doc, indent=1) + "\n", encoding="utf-8")
    skel = body.skeleton
    (root / "skeleton.json").write_text(json.dumps({
        "format": "skeleton", "format_version": 1, "body_model": skel.body_model,
        "description": skel.description, "source": skel.source, "up": list(skel.up),
        "pelvis_forward": list(skel.pelvis_forward), "rest_pose": skel.rest_pose, "roles": dict(skel.roles),
    }, indent=1) + "\n", encoding="utf-8")
    (root / "dataset.json").write_text(json.dumps({
        "generator": "core.calibration.synthetic_dataset.make_synthetic_dataset",
        "parameters": {"subjects": subjects, "trials_per_subject": trials_per_subject,
                       "duration_s": duration_s, "rate_hz": rate_hz, "reference_rate_hz": reference_rate_hz,
                       "noise_deg": noise_deg, "max_shift_s": max_shift_s, "seed": seed,
                       "activities": list(activities), "max_tilt_deg": max_tilt_deg,
                       "long_axis_twist": long_axis_twist, "subject_tilt_deg": subject_tilt_deg,
                       "subject_offset_deg": subject_offset_deg},
        "shifts_s": shifts,
    }, indent=1) + "\n", encoding="utf-8")
    return SyntheticDataset(directory=root, manifest=manifest, truth=truth, skeleton=skel, shifts=shifts,
                            trials=tuple(specs), subject_tables=subject_tables, body=body,
                            noise_deg=noise_deg)
