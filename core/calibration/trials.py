"""The inputs of calibration: trial manifests, rotation recordings with their reference angles,
and the sub-frame time alignment of the two.

A *manifest* lists trials, one per row, as CSV (header ``trial,subject,activity,camera,recording,
reference``; ``activity`` and ``camera`` are optional columns, in any order) or as JSON
(``{"trials": [{"trial": ..., "subject": ..., "recording": ..., "reference": ...}, ...]}``).
Relative paths resolve against the manifest's folder. A *trial* is one ``.npz`` rotation recording
(``core.io.recording``) and one OpenSim ``.mot``/``.sto`` reference (``core.io.motfile``).

Units and conventions:

- times in seconds; reference angles in **degrees** (a file with ``inDegrees=no`` is converted,
  except the pelvis translations ``pelvis_tx/ty/tz``, which stay in metres);
- the alignment shifts the *reference*, never the prediction: a recording frame at time ``t``
  is compared with the reference at ``t + shift`` (paper, section 2.4).

Errors raise ``TrialError`` (a ``ValueError``) naming the file, the row or trial and the field.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import minimize_scalar

from core.io.motfile import MotionFileError, read_mot
from core.io.recording import Recording, RecordingError, load_recording
from core.rotations import rotvec_from_matrix
from core.tables import Skeleton

__all__ = [
    "ALIGN_COORDINATES",
    "TRANSLATIONS",
    "Trial",
    "TrialError",
    "TrialSpec",
    "align_trial",
    "alignment_predictors",
    "check_segments",
    "find_shift",
    "load_manifest",
    "load_trial",
    "load_trials",
    "reference_at",
]

Float = NDArray[np.float64]

#: Reference coordinates the per-trial alignment pools (paper 2.4: bilateral knee, hip and
#: ankle flexion).
ALIGN_COORDINATES = ("knee_angle_r", "knee_angle_l", "hip_flexion_r", "hip_flexion_l",
                     "ankle_angle_r", "ankle_angle_l")
#: (parent role, child role) of the joint behind each alignment coordinate.
ALIGN_JOINTS: Mapping[str, tuple[str, str]] = {
    "knee_angle_r": ("upper_leg_r", "lower_leg_r"), "knee_angle_l": ("upper_leg_l", "lower_leg_l"),
    "hip_flexion_r": ("pelvis", "upper_leg_r"), "hip_flexion_l": ("pelvis", "upper_leg_l"),
    "ankle_angle_r": ("lower_leg_r", "foot_r"), "ankle_angle_l": ("lower_leg_l", "foot_l"),
}
#: OpenSim coordinates in metres, never converted from radians.
TRANSLATIONS = frozenset({"pelvis_tx", "pelvis_ty", "pelvis_tz"})

_REQUIRED = ("trial", "subject", "recording", "reference")
_OPTIONAL = ("activity", "camera")
_COLUMNS = (*_REQUIRED, *_OPTIONAL)


class TrialError(ValueError):
    """A manifest or trial is malformed; the message names the file, row or trial and field."""


@dataclass(frozen=True, slots=True)
class TrialSpec:
    """One manifest row: ids and the two files (absolute after ``load_manifest``)."""

    id: str
    subject: str
    recording: Path
    reference: Path
    activity: str | None = None
    camera: str | None = None


@dataclass(frozen=True, slots=True, eq=False)  # holds arrays: compared by identity
class Trial:
    """A loaded trial: the recording and the reference, ``ref_time [M]`` seconds (strictly
    increasing) and ``reference[name] [M]`` in degrees (metres for ``TRANSLATIONS``)."""

    spec: TrialSpec
    recording: Recording
    ref_time: Float
    reference: Mapping[str, Float]

    def __post_init__(self) -> None:
        where = f"trial {self.spec.id!r}"
        _check_times(self.ref_time, f"{where}: {self.spec.reference.name}: time")
        M = len(self.ref_time)
        for name, values in self.reference.items():
            if values.shape != (M,):
                raise TrialError(f"{where}: {self.spec.reference.name}: {name}: expected [M] = [{M}] "
                                 f"values (M from the time column), got {list(values.shape)}")


# -- manifests -------------------------------------------------------------------------------


def load_manifest(path: str | Path, *, check_files: bool = True) -> list[TrialSpec]:
    """Read a ``.csv`` or ``.json`` manifest (module docstring); paths become absolute.

    ``check_files``: refuse rows whose recording or reference file does not exist, so that a
    long calibration does not fail half-way. Duplicate trial ids are refused.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise TrialError(f"{p}: no such manifest file") from None
    suffix = p.suffix.lower()
    if suffix == ".csv":
        rows = _csv_rows(text, p.name)
    elif suffix == ".json":
        rows = _json_rows(text, p.name)
    else:
        raise TrialError(f"{p.name}: expected a .csv or .json manifest, got suffix {p.suffix!r}")
    base = p.resolve().parent
    specs: list[TrialSpec] = []
    seen: dict[str, str] = {}
    for where, row in rows:
        for key in _REQUIRED:
            if not row.get(key):
                raise TrialError(f"{p.name}: {where}: {key}: expected a non-empty value")
        tid = row["trial"]
        if tid in seen:
            raise TrialError(f"{p.name}: {where} (trial {tid!r}): trial: duplicate id, first given at "
                             f"{seen[tid]}")
        seen[tid] = where
        where = f"{where} (trial {tid!r})"
        files = {key: _resolve(base, row[key]) for key in ("recording", "reference")}
        if check_files:
            for key, f in files.items():
                if not f.is_file():
                    raise TrialError(f"{p.name}: {where}: {key}: no such file {str(f)!r}")
        specs.append(TrialSpec(id=tid, subject=row["subject"], recording=files["recording"],
                               reference=files["reference"], activity=row.get("activity") or None,
                               camera=row.get("camera") or None))
    if not specs:
        raise TrialError(f"{p.name}: expected at least one trial, got none")
    return specs


def _resolve(base: Path, name: str) -> Path:
    f = Path(name).expanduser()
    return f if f.is_absolute() else base / f


def _csv_rows(text: str, doc: str) -> list[tuple[str, dict[str, str]]]:
    reader = csv.reader(io.StringIO(text))
    lines = [(n, row) for n, row in enumerate(reader, start=1) if any(c.strip() for c in row)]
    if not lines:
        raise TrialError(f"{doc}: empty file; expected the header {','.join(_COLUMNS)}")
    header = [c.strip().lower() for c in lines[0][1]]
    unknown = sorted(set(header) - set(_COLUMNS))
    missing = [c for c in _REQUIRED if c not in header]
    if unknown or missing or len(set(header)) != len(header):
        raise TrialError(f"{doc}: line {lines[0][0]}: header: expected the columns "
                         f"{list(_REQUIRED)} and optionally {list(_OPTIONAL)}, once each; got {header}")
    out = []
    for n, row in lines[1:]:
        if len(row) != len(header):
            raise TrialError(f"{doc}: line {n}: expected {len(header)} values ({','.join(header)}), "
                             f"got {len(row)}")
        out.append((f"line {n}", {k: v.strip() for k, v in zip(header, row, strict=True)}))
    return out


def _json_rows(text: str, doc: str) -> list[tuple[str, dict[str, str]]]:
    try:
        data: Any = json.loads(text)
    except json.JSONDecodeError as exc:
        raise TrialError(f"{doc}: not valid JSON: {exc}") from None
    if not isinstance(data, dict) or not isinstance(data.get("trials"), list):
        raise TrialError(f'{doc}: expected an object {{"trials": [...]}}')
    extra = sorted(set(data) - {"trials", "description"})
    if extra:
        raise TrialError(f"{doc}: unknown field(s) {extra}; allowed: ['description', 'trials']")
    out = []
    for i, item in enumerate(data["trials"]):
        where = f"trials[{i}]"
        if not isinstance(item, dict):
            raise TrialError(f"{doc}: {where}: expected an object, got {type(item).__name__}")
        extra = sorted(set(item) - set(_COLUMNS))
        if extra:
            raise TrialError(f"{doc}: {where}: unknown field(s) {extra}; allowed: {sorted(_COLUMNS)}")
        row: dict[str, str] = {}
        for key, value in item.items():
            if value is None and key in _OPTIONAL:
                continue
            if type(value) is int and key not in ("recording", "reference"):
                value = str(value)  # subject 2, camera 1
            if not isinstance(value, str):
                raise TrialError(f"{doc}: {where}: {key}: expected a string, got {value!r}")
            row[key] = value.strip()
        out.append((where, row))
    return out


# -- trials ----------------------------------------------------------------------------------


def load_trial(spec: TrialSpec, *, coordinates: Sequence[str] | None = None) -> Trial:
    """Read a trial's recording and reference (degrees, see the module docstring).

    ``coordinates``: reference columns that must be present (``TrialError`` naming the trial,
    the file and the missing names otherwise). The recording's times must be strictly
    increasing and overlap the reference's time span.
    """
    where = f"trial {spec.id!r}"
    try:
        rec = load_recording(spec.recording)
    except RecordingError as exc:
        raise TrialError(f"{where}: {exc}") from None
    _check_times(rec.t, f"{where}: {spec.recording.name}: t")
    try:
        mot = read_mot(spec.reference)
    except MotionFileError as exc:
        raise TrialError(f"{where}: {exc}") from None
    doc = f"{where}: {spec.reference.name}"
    n_rows, n_cols = mot.header.get("nRows"), mot.header.get("nColumns")
    if n_rows is not None and n_rows.strip().isdigit() and int(n_rows) != len(mot.time):
        raise TrialError(f"{doc}: header nRows={n_rows} but the file has {len(mot.time)} rows")
    if n_cols is not None and n_cols.strip().isdigit() and int(n_cols) != len(mot.labels) + 1:
        raise TrialError(f"{doc}: header nColumns={n_cols} but the file has {len(mot.labels) + 1} "
                         "columns (time included)")
    dup = sorted({n for n in mot.labels if mot.labels.count(n) > 1})
    if dup:
        raise TrialError(f"{doc}: duplicate column(s) {dup}")
    if coordinates is not None:
        missing = [c for c in coordinates if c not in mot.labels]
        if missing:
            raise TrialError(f"{doc}: missing coordinate(s) {missing}; the file has {list(mot.labels)}")
    radians = mot.header.get("inDegrees", "yes").strip().lower() == "no"
    reference: dict[str, Float] = {}
    for k, name in enumerate(mot.labels):
        col = np.ascontiguousarray(mot.data[:, k])
        # read_mot converts every column of an inDegrees=no file; translations are metres
        reference[name] = np.radians(col) if radians and name in TRANSLATIONS else col
    trial = Trial(spec=spec, recording=rec, ref_time=np.asarray(mot.time, dtype=np.float64),
                  reference=reference)
    lo, hi = max(rec.t[0], trial.ref_time[0]), min(rec.t[-1], trial.ref_time[-1])
    if lo > hi:
        raise TrialError(f"{where}: the recording ({rec.t[0]:.3f}..{rec.t[-1]:.3f} s) and the reference "
                         f"({trial.ref_time[0]:.3f}..{trial.ref_time[-1]:.3f} s) do not overlap in time")
    return trial


def load_trials(specs: Sequence[TrialSpec], *, coordinates: Sequence[str] | None = None) -> list[Trial]:
    """``load_trial`` for every spec, in order; duplicate ids are refused."""
    ids = [s.id for s in specs]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise TrialError(f"duplicate trial id(s) {dup}")
    return [load_trial(s, coordinates=coordinates) for s in specs]


def check_segments(trial: Trial, skeleton: Skeleton) -> None:
    """Refuse a recording that lacks a segment of ``skeleton`` (or its rest pose when the
    skeleton's ``rest_pose`` is ``from_stream``, or is declared for another body model)."""
    rec = trial.recording
    where = f"trial {trial.spec.id!r}: {trial.spec.recording.name}"
    have = set(rec.segments)
    missing = {role: name for role, name in skeleton.roles.items() if name not in have}
    if missing:
        raise TrialError(f"{where}: recording lacks segment(s) {sorted(set(missing.values()))} "
                         f"(roles {sorted(missing)}) that the {skeleton.body_model} skeleton needs; "
                         f"it has {list(rec.segments)}")
    if rec.body_model is not None and rec.body_model != skeleton.body_model:
        raise TrialError(f"{where}: body_model: recording is for {rec.body_model!r}, "
                         f"skeleton for {skeleton.body_model!r}")
    if skeleton.rest_pose == "from_stream" and rec.rest is None:
        raise TrialError(f"{where}: rest: the {skeleton.body_model} skeleton takes its rest pose "
                         "from the stream, and the recording has none")


def reference_at(trial: Trial, t: ArrayLike, shift_s: float = 0.0, *,
                 coordinates: Sequence[str] | None = None) -> dict[str, Float]:
    """The reference resampled (linearly) at times ``t + shift_s`` (seconds), NaN outside
    the reference's time span; all columns, or ``coordinates``."""
    x = np.asarray(t, dtype=np.float64) + float(shift_s)
    names = list(trial.reference) if coordinates is None else list(coordinates)
    missing = [n for n in names if n not in trial.reference]
    if missing:
        raise TrialError(f"trial {trial.spec.id!r}: no reference coordinate(s) {missing}")
    return {n: np.interp(x, trial.ref_time, trial.reference[n], left=np.nan, right=np.nan)
            for n in names}


def _check_times(t: Float, where: str) -> None:
    if t.ndim != 1 or len(t) < 2:
        raise TrialError(f"{where}: expected at least 2 times [M], got shape {list(t.shape)}")
    if not np.isfinite(t).all():
        i = int(np.flatnonzero(~np.isfinite(t))[0])
        raise TrialError(f"{where}: expected finite times, row {i} is {t[i]}")
    steps = np.diff(t)
    if not (steps > 0).all():
        i = int(np.flatnonzero(steps <= 0)[0]) + 1
        raise TrialError(f"{where}: expected strictly increasing times; row {i} ({t[i]:.6f} s) is not "
                         f"after row {i - 1} ({t[i - 1]:.6f} s)")


# -- alignment -------------------------------------------------------------------------------

_MIN_FRAMES = 10
_NO_OVERLAP = 1e300


def find_shift(
    t: ArrayLike,
    predictors: Sequence[ArrayLike],
    ref_time: ArrayLike,
    targets: Sequence[ArrayLike],
    *,
    window_s: float = 0.5,
    step_s: float | None = None,
) -> float:
    """The shift ``s`` (seconds, ``|s| <= window_s``) of the reference that best fits the
    predictors: minimises the pooled centred residual of ``target_i(t + s) ~ P_i b_i + a_i``.

    Args:
        t: recording times ``[T]``, seconds, increasing.
        predictors: per pair ``P_i [T, P]`` (e.g. a joint's three swing-twist components) or
            ``[T]`` (one predicted angle); NaN frames are left out.
        ref_time: reference times ``[M]``, seconds, increasing.
        targets: per pair the reference series ``y_i [M]`` (NaN allowed).
        window_s: largest shift tried.
        step_s: grid step; default the finer of the reference and recording sample intervals.

    The cost is ``sum_i RSS_i / sum_i n_i`` over the frames each pair can use (frames pushed
    outside the reference are not counted, so losing frames is not rewarded). A grid search
    over ``[-window_s, window_s]`` is refined by a bounded scalar minimisation within one grid
    step of the best grid point. Table-free: works before any calibration exists.
    """
    tt = np.asarray(t, dtype=np.float64)
    rt = np.asarray(ref_time, dtype=np.float64)
    if tt.ndim != 1 or rt.ndim != 1 or len(tt) < 2 or len(rt) < 2:
        raise ValueError(f"find_shift: expected t [T] and ref_time [M] with at least 2 times, got "
                         f"{list(tt.shape)} and {list(rt.shape)}")
    if not (np.diff(tt) > 0).all() or not (np.diff(rt) > 0).all():
        raise ValueError("find_shift: t and ref_time must be strictly increasing")
    if len(predictors) != len(targets) or not predictors:
        raise ValueError(f"find_shift: expected as many predictors as targets (at least one), got "
                         f"{len(predictors)} and {len(targets)}")
    if not (math.isfinite(window_s) and window_s >= 0):
        raise ValueError(f"find_shift: window_s: expected a non-negative number, got {window_s!r}")
    pairs: list[tuple[Float, Float]] = []
    for i, (p, y) in enumerate(zip(predictors, targets, strict=True)):
        P = np.asarray(p, dtype=np.float64)
        P = P[:, None] if P.ndim == 1 else P
        Y = np.asarray(y, dtype=np.float64)
        if P.ndim != 2 or P.shape[0] != len(tt):
            raise ValueError(f"find_shift: predictors[{i}]: expected [T] or [T, P] with T = {len(tt)}, "
                             f"got {list(np.shape(p))}")
        if Y.shape != rt.shape:
            raise ValueError(f"find_shift: targets[{i}]: expected [M] = [{len(rt)}] (M from ref_time), "
                             f"got {list(Y.shape)}")
        pairs.append((P, Y))
    ok_rows = [np.isfinite(P).all(axis=1) for P, _ in pairs]

    def cost(s: float) -> float:
        rss, n = 0.0, 0
        for (P, Y), ok in zip(pairs, ok_rows, strict=True):
            y = np.interp(tt + s, rt, Y, left=np.nan, right=np.nan)
            use = ok & np.isfinite(y)
            m = int(use.sum())
            if m < max(_MIN_FRAMES, P.shape[1] + 2):
                continue
            X, yy = P[use], y[use]
            X = X - X.mean(axis=0)
            yy = yy - yy.mean()
            b = np.linalg.lstsq(X, yy, rcond=None)[0]
            r = yy - X @ b
            rss += float(r @ r)
            n += m
        return rss / n if n else _NO_OVERLAP

    if step_s is None:
        step_s = float(min(np.median(np.diff(rt)), np.median(np.diff(tt))))
    if not (math.isfinite(step_s) and step_s > 0):
        raise ValueError(f"find_shift: step_s: expected a positive number, got {step_s!r}")
    if window_s == 0:
        return 0.0
    n_steps = max(1, math.ceil(window_s / step_s - 1e-9))
    grid = np.linspace(-window_s, window_s, 2 * n_steps + 1)
    costs = np.array([cost(float(s)) for s in grid])
    best = int(np.argmin(costs))
    if costs[best] >= _NO_OVERLAP:
        raise ValueError(f"find_shift: no shift within ±{window_s} s leaves {_MIN_FRAMES} frames where "
                         "predictors and reference are both defined")
    lo = float(grid[max(best - 1, 0)])
    hi = float(grid[min(best + 1, len(grid) - 1)])
    res = minimize_scalar(cost, bounds=(lo, hi), method="bounded",
                          options={"xatol": min(1e-6, step_s * 1e-3)})
    s_ref = float(res.x)
    return s_ref if cost(s_ref) <= costs[best] else float(grid[best])


def alignment_predictors(trial: Trial, skeleton: Skeleton,
                         coordinates: Sequence[str] = ALIGN_COORDINATES) -> dict[str, Float]:
    """Table-free predictors for ``find_shift``: per alignment coordinate, the rotation vector
    ``[T, 3]`` (degrees, parent frame) of its joint's rest-corrected motion
    ``R_P^T R_C (rest_P^T rest_C)^T``; NaN where a segment is missing. Coordinates the
    reference lacks are skipped."""
    check_segments(trial, skeleton)
    rec = trial.recording
    index = {n: i for i, n in enumerate(rec.segments)}
    out: dict[str, Float] = {}
    for name in coordinates:
        if name not in ALIGN_JOINTS:
            raise TrialError(f"alignment coordinate {name!r}: no joint known; known: {list(ALIGN_JOINTS)}")
        if name not in trial.reference:
            continue
        p, c = (index[skeleton.roles[r]] for r in ALIGN_JOINTS[name])
        local = np.swapaxes(rec.R[:, p], -1, -2) @ rec.R[:, c]
        if rec.rest is not None:
            local = local @ (rec.rest[p].T @ rec.rest[c]).T
        ok = np.isfinite(local).all(axis=(1, 2))
        vec = np.full((len(rec.t), 3), np.nan)
        if ok.any():
            vec[ok] = np.degrees(rotvec_from_matrix(local[ok]))
        out[name] = vec
    return out


def align_trial(trial: Trial, skeleton: Skeleton, *, coordinates: Sequence[str] = ALIGN_COORDINATES,
                window_s: float = 0.5, step_s: float | None = None) -> float:
    """The trial's reference shift (seconds) from ``find_shift`` on ``alignment_predictors``
    pooled over ``coordinates`` (those the reference has)."""
    preds = alignment_predictors(trial, skeleton, coordinates)
    if not preds:
        raise TrialError(f"trial {trial.spec.id!r}: {trial.spec.reference.name}: none of the alignment "
                         f"coordinates {list(coordinates)} is in the reference")
    return find_shift(trial.recording.t, list(preds.values()), trial.ref_time,
                      [trial.reference[n] for n in preds], window_s=window_s, step_s=step_s)
