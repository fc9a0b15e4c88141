"""``fit_table``: the trials' motions and aligned references, each joint's fit, the pelvis
rotation surrogate, the document and its diagnostics (``FitResult``)."""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from core.calibration.fitting.acceptance import accept
from core.calibration.fitting.document import (
    _channel_doc,
    _document,
    _joint_doc,
    _raw_channel_doc,
    _rule_text,
)
from core.calibration.fitting.joint_fit import _ChannelFit, _JointFit, _RowData
from core.calibration.fitting.motions import (
    _EYE,
    Row,
    _out_name,
    _principal_components,
    _trial_label,
    joint_motions,
    map_joints,
)
from core.calibration.fitting.settings import FitSettings
from core.calibration.thresholds import DEFAULT_THRESHOLDS, ValidationThresholds
from core.calibration.trials import ALIGN_COORDINATES, Trial, find_shift, reference_at
from core.pelvis import PelvisSpec, relative_yaw_deg_array, travel_velocity_series
from core.rotations import (
    check_unit_vector,
    orthonormalize,
)
from core.tables import (
    ChannelSpec,
    JointSpec,
    Skeleton,
    Table,
    load_table,
    parse_table,
)

Float = NDArray[np.float64]
_DEFAULT_SETTINGS = FitSettings()


@dataclass(frozen=True)
class FitResult:
    """What ``fit_table`` returns.

    ``table`` is parsed from ``document`` (JSON-ready, the ``calibrations/`` schema);
    ``shifts``: trial id -> reference time shift (s); ``diagnostics``: ``channels`` (per output
    channel base name: component, signs, lambda, CV errors, in-sample r, ...), ``joints`` (per
    joint: candidates, chosen twist axis, tilts), ``skipped`` (channels not fitted, and why),
    ``pelvis_rotation`` (how the surrogate's sign and offset were set).
    """

    table: Table
    document: dict[str, Any]
    shifts: Mapping[str, float]
    diagnostics: Mapping[str, Any]



def _assemble(trials: Sequence[Trial], skeleton: Skeleton, joints: Sequence[JointSpec],
              names: Sequence[str], settings: FitSettings, subject_index: Mapping[str, int],
              ) -> tuple[dict[Row, _RowData], dict[str, float]]:
    """Motions and shifted references of every trial, valid frames only."""
    align_rows = {}
    for joint in joints:
        for side in joint.sides:
            for ch in joint.channels:
                name = _out_name(ch.name, side)
                if name in ALIGN_COORDINATES:
                    align_rows[name] = (joint.name, side)
    parts: dict[Row, list[tuple[Float, int, int, dict[str, Float]]]] = {}
    shifts: dict[str, float] = {}
    for ti, trial in enumerate(trials):
        rec = trial.recording
        try:
            motions = joint_motions(rec, skeleton, joints)
        except ValueError as exc:
            raise ValueError(f"trial {_trial_label(trial)}: {exc}") from None
        shift = 0.0
        if settings.align:
            preds, targets = [], []
            for name, row in align_rows.items():
                if name in trial.reference:
                    preds.append(_principal_components(motions[row]))
                    targets.append(np.asarray(trial.reference[name], dtype=np.float64))
            if preds:
                shift = float(find_shift(rec.t, preds, trial.ref_time, targets,
                                         window_s=settings.align_window_s, step_s=settings.align_step_s))
        shifts[_trial_label(trial)] = shift
        ref = reference_at(trial, rec.t, shift_s=shift)
        subj = subject_index[str(trial.spec.subject)]
        for row, M in motions.items():
            ok = np.isfinite(M).all(axis=(1, 2))
            side = row[1]
            chan = {}
            for base in names:
                name = _out_name(base, side)
                if name in ref:
                    chan[name] = np.asarray(ref[name], dtype=np.float64)[ok]
            parts.setdefault(row, []).append((M[ok], ti, subj, chan))
    rows: dict[Row, _RowData] = {}
    for row, items in parts.items():
        keys = set(items[0][3]).intersection(*(set(it[3]) for it in items))
        rows[row] = _RowData(
            M=np.concatenate([it[0] for it in items]),
            trial=np.concatenate([np.full(len(it[0]), it[1], dtype=np.intp) for it in items]),
            subject=np.concatenate([np.full(len(it[0]), it[2], dtype=np.intp) for it in items]),
            ref={k: np.concatenate([it[3][k] for it in items]) for k in keys},
        )
    return rows, shifts


def _anatomical_triad(trials: Sequence[Trial], skeleton: Skeleton, joint: JointSpec) -> Float | None:
    """The world's anatomical axes at rest, rows ``(M, A, V)`` (lateral, forward, up), in the
    joint's parent frame at rest (the root: the pelvis's), averaged over the trials' rest poses;
    None without a usable rest pose or forward direction. ``V`` is the skeleton's up axis,
    ``A`` the horizontal part of the rest pelvis's forward axis (``pelvis_forward``). For a
    bilateral joint the first side's parent is used (the table shares its axes over sides)."""
    side = joint.sides[0]
    frame = joint.parent[side] or joint.child[side]
    total = np.zeros((3, 3))
    for trial in trials:
        rec = trial.recording
        if rec.rest is None:
            if skeleton.rest_pose != "identity":
                return None
            rest_of = {name: _EYE for name in rec.segments}
        else:
            rest_of = dict(zip(rec.segments, rec.rest, strict=True))
        pelvis = skeleton.roles["pelvis"]
        if pelvis not in rest_of or frame not in rest_of:
            return None
        up = check_unit_vector(skeleton.up if rec.up is None else rec.up, name="up", tol=1e-3)
        fwd = rest_of[pelvis] @ np.asarray(skeleton.pelvis_forward, dtype=np.float64)
        fwd = fwd - (fwd @ up) * up
        norm = float(np.linalg.norm(fwd))
        if norm < 0.1:  # the rest pelvis faces up or down: no forward direction
            return None
        A = fwd / norm
        world = np.stack([np.cross(A, up), A, up])  # rows M, A, V
        total += world @ rest_of[frame]  # rows: the axes in the frame's coordinates
    out: Float = orthonormalize(total)
    return out


def _travel_yaw(trials: Sequence[Trial], skeleton: Skeleton, joint: JointSpec,
                shifts: Mapping[str, float], template_ch: ChannelSpec) -> tuple[int, float, str]:
    """Sign and offset of the pelvis_rotation surrogate: least squares when possible."""
    name = template_ch.name
    why = ""
    if not all(name in t.reference for t in trials):
        why = f"no {name!r} reference in every trial"
    elif not all(t.recording.root is not None for t in trials):
        why = "a recording without root positions"
    if why:
        return (template_ch.sign[None], template_ch.offset_deg,
                f"template {name} sign and offset copied ({why})")
    spec = PelvisSpec()
    forward_local = np.asarray(skeleton.pelvis_forward, dtype=np.float64)
    yaws, refs = [], []
    for trial in trials:
        rec = trial.recording
        assert rec.root is not None
        up_arr = check_unit_vector(skeleton.up if rec.up is None else rec.up, name="up", tol=1e-3)
        up = (float(up_arr[0]), float(up_arr[1]), float(up_arr[2]))
        pelvis = rec.segments.index(joint.child[None])
        forward = rec.R[:, pelvis] @ forward_local
        vel = travel_velocity_series(rec.t, rec.root, spec, up)
        yaws.append(relative_yaw_deg_array(forward, vel, up, spec.min_speed_m_s))
        refs.append(np.asarray(reference_at(trial, rec.t, shift_s=shifts[_trial_label(trial)])[name]))
    yaw, ref = np.concatenate(yaws), np.concatenate(refs)
    ok = np.isfinite(yaw) & np.isfinite(ref)
    if ok.sum() < 2:
        return (template_ch.sign[None], template_ch.offset_deg,
                f"template {name} sign and offset copied (fewer than 2 frames with a defined yaw)")
    fits = []
    for sign in (1, -1):
        resid = ref[ok] - sign * yaw[ok]
        offset = float(resid.mean())
        fits.append((float(np.mean((resid - offset) ** 2)), sign, offset))
    mse, sign, offset = min(fits)
    return sign, offset, (f"sign and offset fitted by least squares on {int(ok.sum())} frames "
                          f"(rms residual {math.sqrt(mse):.2f} deg)")


class _Timer:
    """Seconds per phase, summed, from a caller's clock (core reads none itself)."""

    def __init__(self, clock: Callable[[], float] | None) -> None:
        self.clock = clock
        self.seconds: dict[str, float] = {}
        self.last = clock() if clock is not None else 0.0

    def __call__(self, phase: str) -> None:
        if self.clock is not None:
            now = self.clock()
            self.seconds[phase] = self.seconds.get(phase, 0.0) + now - self.last
            self.last = now


def _classify(joint: JointSpec, trials: Sequence[Trial]
              ) -> tuple[list[ChannelSpec], list[ChannelSpec], list[dict[str, Any]]]:
    """The joint's component channels to fit (a reference in every trial), its raw-component
    informational channels (``knee_c1``) without a reference, and the skipped ones."""
    fitted, raw, skipped = [], [], []
    for ch in joint.channels:
        if ch.source != "components":
            continue
        lacking = [(_trial_label(t), _out_name(ch.name, s)) for t in trials for s in joint.sides
                   if _out_name(ch.name, s) not in t.reference]
        if not lacking:
            fitted.append(ch)
        elif ch.role == "informational" and re.fullmatch(rf"{joint.name}_c[012]", ch.name):
            raw.append(ch)
        else:
            missing = sorted({n for _, n in lacking})
            where = sorted({t for t, _ in lacking})
            skipped.append({"channel": ch.name, "joint": joint.name, "reference": missing,
                            "trials": where[:10], "n_trials": len(where),
                            "reason": f"no reference coordinate {missing} in {len(where)} of "
                                      f"{len(trials)} trials (first: {where[0]})"})
    return fitted, raw, skipped


def fit_table(
    trials: Sequence[Trial],
    skeleton: Skeleton,
    *,
    template: Table | str = "soma_gemx",
    settings: FitSettings = _DEFAULT_SETTINGS,
    table_id: str,
    version: str = "1.0.0",
    title: str = "",
    estimator: str = "",
    provenance: Mapping[str, Any] | None = None,
    heldout: Mapping[str, Mapping[str, float | bool]] | None = None,
    thresholds: ValidationThresholds = DEFAULT_THRESHOLDS,
    clock: Callable[[], float] | None = None,
) -> FitResult:
    """Fit a calibration table for ``skeleton`` to the trials' reference angles (three phases).

    ``provenance`` is merged into the document's (``dataset``, ``date``, ...; the date is
    the caller's: core reads no clock). ``heldout``: optional per output channel
    (``knee_angle_r``) held-out metrics (``mae_deg``, ``cmae_deg``, ``r``, ``rmse_deg``,
    ``r_unreliable``: ``Evaluation.heldout_for_channels``), written to the
    channels; a clinical channel's regime then follows its mean held-out r (>= 0.8 strong,
    >= 0.6 moderate, else limited). Each clinical channel is judged by ``thresholds``
    (``fitting.acceptance``): one failing on any side is demoted to informational. The status
    is ``validated`` only when the provenance holds ``validation`` and ``metrics`` (with
    ``metrics.subjects`` >= ``thresholds.min_subjects``) and at least one channel passes, else
    ``uncalibrated``; ``provenance.acceptance`` records the thresholds and every verdict.
    ``clock`` (e.g. ``time.perf_counter``): phase timings in ``diagnostics["timings_s"]``.
    Raises ``ValueError`` for no trials, a trial lacking a segment (naming both), or nothing
    to fit.
    """
    if not trials:
        raise ValueError("fit_table: no trials")
    timer = _Timer(clock)
    tmpl = load_table(template) if isinstance(template, str) else template
    joints = map_joints(tmpl, skeleton)
    subjects = sorted({str(t.spec.subject) for t in trials})
    subject_index = {s: i for i, s in enumerate(subjects)}
    names = sorted({ch.name for j in joints for ch in j.channels if ch.source == "components"})
    rows, shifts = _assemble(trials, skeleton, joints, names, settings, subject_index)
    timer("motions and alignment")
    rng = np.random.default_rng(settings.seed)
    skipped: list[dict[str, Any]] = []
    chan_diag: dict[str, Any] = {}
    joint_diag: dict[str, Any] = {}
    joint_docs: list[dict[str, Any]] = []
    yaw_note = ""
    for joint in joints:
        fitted, raw, skipped_here = _classify(joint, trials)
        skipped += skipped_here
        if not fitted:
            joint_diag[joint.name] = {"skipped": "no component channel of this joint has a reference"}
            continue
        jf = _JointFit(joint, {s: rows[(joint.name, s)] for s in joint.sides}, fitted, settings, rng)
        triads: list[tuple[str, Float]] = [("parent ", _EYE)]
        anatomical = _anatomical_triad(trials, skeleton, joint)
        if anatomical is not None:
            triads.insert(0, ("rest ", anatomical))
        axes, chans = jf.axes(triads)
        timer("phases 1-2: axes")
        jf.weights(axes, chans)
        timer("phase 3: weights")
        joint_diag[joint.name] = jf.diag
        free = [c for c in range(3) if c not in {cf.component for cf in chans.values()}]
        out_channels: list[dict[str, Any]] = []
        for ch in joint.channels:
            if ch.source == "travel_yaw":
                sign, offset, yaw_note = _travel_yaw(trials, skeleton, joint, shifts, ch)
                out_channels.append(_channel_doc(ch, joint, sign={None: sign}, weights=None,
                                                 offset=offset, component=ch.component, r=None,
                                                 heldout=heldout, notes=yaw_note))
            elif ch.name in chans:
                cf = chans[ch.name]
                note = f"; {cf.sign_note}" if cf.sign_note else ""
                out_channels.append(_channel_doc(
                    ch, joint, sign=cf.sign, weights=cf.weights, offset=cf.offset,
                    component=cf.component, r=cf.in_sample_r, heldout=heldout,
                    notes=f"fitted: ridge lambda {cf.lam:g} on standardised components "
                          f"({_rule_text(settings)}){note}"))
                chan_diag[ch.name] = _channel_diag(joint, cf, jf.diag)
            elif ch in raw and free:
                out_channels.append(_raw_channel_doc(ch, joint, free.pop(0)))
        joint_docs.append(_joint_doc(joint, axes, out_channels))
    if not joint_docs:
        raise ValueError(f"fit_table: no channel of template {tmpl.id!r} has a reference coordinate "
                         f"in every trial (skipped: {[s['channel'] for s in skipped]})")
    judged = accept(joint_docs, heldout, provenance, thresholds)
    document = _document(tmpl, skeleton, judged.joints, trials, subjects, shifts, settings, skipped,
                         table_id=table_id, version=version, title=title, estimator=estimator,
                         provenance=provenance, status=judged.status, acceptance=judged.record)
    table = parse_table(document, doc=table_id, skeleton=skeleton)
    timer("document")
    diagnostics: dict[str, Any] = {"channels": chan_diag, "joints": joint_diag, "skipped": skipped,
                                   "pelvis_rotation": yaw_note or "no travel_yaw channel in the template"}
    if clock is not None:
        diagnostics["timings_s"] = dict(timer.seconds)
    return FitResult(table=table, document=document, shifts=shifts, diagnostics=diagnostics)


def _channel_diag(joint: JointSpec, cf: _ChannelFit, joint_diag: Mapping[str, Any]) -> dict[str, Any]:
    return {
        "joint": joint.name, "component": cf.component,
        "sign": {str(s): v for s, v in cf.sign.items()}, "sign_note": cf.sign_note,
        "phase1_r": {str(s): round(v, 4) for s, v in cf.phase1_r.items()},
        "initial_offset_deg": round(cf.initial_offset, 4),
        "weights": list(cf.weights), "offset_deg": cf.offset, "lambda": cf.lam, "cv": cf.cv,
        "in_sample_r": {str(s): round(v, 4) for s, v in cf.in_sample_r.items()},
        "e1_candidate": joint_diag["e1_candidate"], "tilt_deg": joint_diag["tilt_deg"],
    }
