"""Calibration fitting: recovery of a known table on held-out synthetic subjects, alignment,
the ridge penalty on collinear components, the written document, and clear errors."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from core.calibration.fitting import (
    FitResult,
    FitSettings,
    align_trial,
    fit_table,
    joint_components_about,
    joint_motions,
    map_joints,
    ridge_fit,
    select_lambda,
    write_table,
)
from core.calibration.synthetic_dataset import make_synthetic_dataset
from core.calibration.thresholds import ValidationThresholds
from core.calibration.trials import Trial, load_trials, reference_at
from core.extractor import extract_batch, joint_components
from core.filters import FilterSpec
from core.pelvis import PelvisSpec, relative_yaw_deg_array, travel_velocity_series
from core.tables import Table, load_table

OFF = FilterSpec(kind="none")
FLEXION = ("knee_angle", "hip_flexion", "ankle_angle", "arm_flex", "elbow_flex", "lumbar_extension")
HELD_OUT = "S05"


@pytest.fixture(scope="module")
def cohort(tmp_path_factory: pytest.TempPathFactory) -> tuple[Any, list[Trial]]:
    ds = make_synthetic_dataset(tmp_path_factory.mktemp("synth"), subjects=5, trials_per_subject=3,
                                duration_s=5.0, noise_deg=1.0, max_shift_s=0.1, seed=3)
    return ds, load_trials(ds.trials)


@pytest.fixture(scope="module")
def fitted(cohort: tuple[Any, list[Trial]]) -> FitResult:
    ds, trials = cohort
    train = [t for t in trials if t.spec.subject != HELD_OUT]
    return fit_table(train, ds.skeleton, table_id="synth_fit", provenance={"dataset": "synthetic",
                                                                           "date": "2026-12-13"})


def errors(trial: Trial, table: Table, shift: float) -> dict[str, np.ndarray]:
    rec = trial.recording
    series = extract_batch(table, rec.R, rec.t, segments=rec.segments, rest=rec.rest, filter=OFF)
    ref = reference_at(trial, rec.t, shift)
    out = {}
    for k, ch in enumerate(series.channels):
        e = series.angles[:, k] - ref[ch.name] if ch.name in ref else np.zeros(0)
        if np.isfinite(e).any():  # not pelvis_rotation: no root positions, no surrogate
            out[ch.name] = e[np.isfinite(e)]
    return out


# -- recovery --------------------------------------------------------------------------------


def test_fitted_table_matches_the_reference_on_held_out_subjects(
        cohort: tuple[Any, list[Trial]], fitted: FitResult) -> None:
    ds, trials = cohort
    test = [t for t in trials if t.spec.subject == HELD_OUT]
    pooled: dict[str, list[np.ndarray]] = {}
    centred: dict[str, list[np.ndarray]] = {}
    for trial in test:
        shift = align_trial(trial, fitted.table)
        assert shift == pytest.approx(ds.shifts[trial.spec.id], abs=2e-3)
        for name, e in errors(trial, fitted.table, shift).items():
            pooled.setdefault(name, []).append(e)
            centred.setdefault(name, []).append(e - e.mean())
    mae = {name: float(np.abs(np.concatenate(e)).mean()) for name, e in pooled.items()}
    cmae = {name: float(np.abs(np.concatenate(e)).mean()) for name, e in centred.items()}
    clinical = [c.name for c in fitted.table.channels if c.role == "clinical"]
    assert set(clinical) <= set(mae)
    flexion = [mae[n] for n in clinical if n.removesuffix("_r").removesuffix("_l") in FLEXION]
    assert len(flexion) == 11
    # 1 deg of rotation noise per segment, and the held-out subject's own table deviates from
    # the cohort's by up to 1 deg of offset and axis tilt: MAE near 1 deg is the floor
    assert np.mean(flexion) < 1.2 and max(flexion) < 1.75, mae
    assert max(mae[n] for n in clinical) < 2.0, mae
    assert max(cmae[n] for n in clinical) < 1.2, cmae  # waveforms track to the noise


def test_shifts_are_found_within_a_couple_of_ms(cohort: tuple[Any, list[Trial]],
                                                 fitted: FitResult) -> None:
    ds, _ = cohort
    assert len(fitted.shifts) == 12
    for tid, shift in fitted.shifts.items():  # table-free alignment of the training trials
        assert shift == pytest.approx(ds.shifts[tid], abs=3e-3), tid


def test_ball_joints_get_the_truths_twist_axis_candidate(cohort: tuple[Any, list[Trial]],
                                                          fitted: FitResult) -> None:
    ds, _ = cohort
    truth = {j.name: j for j in ds.truth.joints}
    for joint in fitted.table.joints:
        if joint.name in ("hip", "shoulder"):  # three-axis joints with large motion
            cos = abs(float(np.dot(joint.e1, truth[joint.name].e1)))
            assert math.degrees(math.acos(min(cos, 1.0))) < 15.0, joint.name  # the others: ~90 deg
            diag = fitted.diagnostics["joints"][joint.name]
            assert diag["e1_candidate"].startswith("rest ")
            assert diag["tilt_deg"]["e1"] <= 15.0


def yaw_channel(table: Table) -> Any:
    return next(c for j in table.joints for c in j.channels if c.source == "travel_yaw")


def test_channels_signs_and_status(cohort: tuple[Any, list[Trial]], fitted: FitResult) -> None:
    ds, _ = cohort
    table = fitted.table
    assert table.status == "uncalibrated" and not table.is_clinical
    assert table.body_model == "SYNTH"
    names = [c.name for c in table.channels]
    assert "knee_angle_r" in names and "elbow_flex_l" in names
    yaw, true_yaw = yaw_channel(table), yaw_channel(ds.truth)  # the walking trials have root positions
    assert yaw.sign == true_yaw.sign and yaw.offset_deg == pytest.approx(true_yaw.offset_deg, abs=0.5)
    assert "least squares" in fitted.diagnostics["pelvis_rotation"]
    for joint in table.joints:
        assert all(abs(float(np.linalg.norm(e)) - 1.0) < 1e-5 for e in (joint.e1, joint.e2, joint.e3))
        for ch in joint.channels:
            if ch.role == "clinical":
                assert ch.component is not None and ch.weights[ch.component] > 0
            if ch.name in FLEXION:  # one dominant weight near 1, small cross terms (paper A3)
                assert 0.6 < ch.weights[ch.component or 0] < 1.4
                assert sorted(abs(w) for w in ch.weights)[1] < 0.4
        raw = [c for c in joint.channels if c.role == "informational" and c.source == "components"]
        used = {c.component for c in joint.channels if c.role == "clinical"}
        for c in raw:  # unit weight on a component no clinical channel was assigned to
            assert c.component not in used and c.weights[c.component or 0] == 1.0
    diag = fitted.diagnostics["channels"]["hip_flexion"]
    assert set(diag) >= {"component", "sign", "lambda", "in_sample_r", "e1_candidate", "tilt_deg", "cv"}
    assert min(diag["in_sample_r"].values()) > 0.99


# -- phases in isolation ---------------------------------------------------------------------


def test_joint_motions_give_the_extractors_components(cohort: tuple[Any, list[Trial]]) -> None:
    ds, trials = cohort
    rec = trials[0].recording
    joints = map_joints(ds.truth, ds.skeleton)
    motions = joint_motions(rec, ds.skeleton, joints)
    expected = joint_components(ds.truth, rec.R, segments=rec.segments, rest=rec.rest)  # [T, N, 3]
    row = 0
    for joint in ds.truth.joints:
        for side in joint.sides:
            got = joint_components_about(motions[(joint.name, side)], *(np.asarray(e) for e in
                                                                       (joint.e1, joint.e2, joint.e3)))
            np.testing.assert_allclose(got, expected[:, row], atol=1e-6)
            row += 1


def collinear(seed: int, n: int = 400) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A hinge's two components: both ~ the angle, differing by 0.002 degrees of noise."""
    rng = np.random.default_rng(seed)
    theta = rng.uniform(0.0, 60.0, n)
    X = np.column_stack([theta + rng.normal(0, 0.002, n), theta + rng.normal(0, 0.002, n)])
    y = theta + rng.normal(0, 1.0, n)
    return X, y, np.repeat(np.arange(4), n // 4)


def test_ridge_bounds_collinear_weights_and_extrapolates_sanely() -> None:
    X, y, groups = collinear(seed=3)
    plain = ridge_fit(X, y, 0.0)
    lam, report = select_lambda(X, y, groups, FitSettings().ridge_lambdas, folds=4)
    ridge = ridge_fit(X, y, lam)
    assert lam > 0 and report["folds"] == 4  # 4 groups <= 4 folds: leave-one-group-out
    assert np.abs(plain.weights).max() > 3.0  # large cancelling weights...
    assert plain.weights.sum() == pytest.approx(1.0, abs=0.05)
    assert np.abs(ridge.weights).max() < 0.8  # ...the penalty shares the load
    assert ridge.weights.sum() == pytest.approx(1.0, abs=0.05)
    in_range = [float(np.mean((y - f.intercept - X @ f.weights) ** 2)) for f in (plain, ridge)]
    assert in_range[1] < in_range[0] * 1.02  # no measurable in-range cost
    # past the range (a deep squat) the components drift apart by 2 %: 120 vs 122.4 degrees
    far = np.array([120.0, 122.4])
    truth = 120.0
    assert abs(plain.intercept + far @ plain.weights - truth) > 5.0
    assert abs(ridge.intercept + far @ ridge.weights - truth) < 2.0


def test_ridge_leaves_the_intercept_free_and_drops_flat_columns() -> None:
    rng = np.random.default_rng(2)
    x = rng.normal(0, 10, 500)
    X = np.column_stack([x, np.full(500, 3.0)])
    y = x + 40.0
    fit = ridge_fit(X, y, 1.0)  # heavy penalty: the weight shrinks, not the offset
    assert fit.weights[1] == 0.0
    assert fit.weights[0] == pytest.approx(0.5)  # a weight of 1 shrinks by (1 + lambda)^-1
    assert fit.intercept == pytest.approx(y.mean() - fit.weights[0] * x.mean())


def test_ridge_scale_target_keeps_a_nearly_constant_component_from_a_large_weight() -> None:
    rng = np.random.default_rng(4)
    theta = rng.uniform(0, 60, 1000)
    tiny = 0.01 * np.sin(theta / 7.0)  # a component that barely moves (second-order leakage)
    X = np.column_stack([theta, tiny])
    y = theta + 30.0 * tiny + rng.normal(0, 0.5, 1000)
    column = ridge_fit(X, y, 0.01, scale="column")
    target = ridge_fit(X, y, 0.01)
    assert abs(column.weights[1]) > 20.0  # standardised per column: no penalty to speak of
    assert abs(target.weights[1]) < 1.0
    assert target.weights[0] == pytest.approx(1.0, abs=0.02)


def test_select_lambda_without_groups_and_bad_settings() -> None:
    X, y, _ = collinear(seed=1, n=40)
    lam, report = select_lambda(X, y, np.zeros(40), (0.0, 0.01, 1.0))
    assert lam == 0.01 and "no CV" in report["rule"]
    with pytest.raises(ValueError, match="max_tilt_deg"):
        FitSettings(max_tilt_deg=60)
    with pytest.raises(ValueError, match="ridge_lambdas"):
        FitSettings(ridge_lambdas=())
    with pytest.raises(ValueError, match="inner_folds"):
        FitSettings(inner_folds=1)


# -- the document ----------------------------------------------------------------------------


def test_written_document_loads_and_round_trips(cohort: tuple[Any, list[Trial]], fitted: FitResult,
                                                tmp_path: Path) -> None:
    ds, _ = cohort
    path = tmp_path / "synth_fit.json"
    write_table(path, fitted.document)
    text = path.read_text(encoding="utf-8")
    assert text.endswith("}\n") and not text.endswith("\n\n")
    assert json.loads(text) == fitted.document
    table = load_table(path, skeleton=ds.skeleton)
    assert [c.name for c in table.channels] == [c.name for c in fitted.table.channels]
    prov = table.provenance
    assert prov["dataset"] == "synthetic" and prov["date"] == "2026-12-13"
    assert prov["subjects"] == ["S01", "S02", "S03", "S04"] and len(prov["trials"]) == 12
    assert prov["settings"]["max_tilt_deg"] == 15.0 and prov["shifts_s"]["n"] == 12
    doc = json.loads(text)
    hip = next(j for j in doc["joints"] if j["name"] == "hip")
    assert isinstance(next(c for c in hip["channels"] if c["name"] == "hip_flexion")["in_sample_r"], dict)


def test_status_is_validated_only_with_heldout_results(cohort: tuple[Any, list[Trial]]) -> None:
    """Held-out results that pass the thresholds (here a lowered min_r, so that the regime
    follows a moderate mean r) validate; channels without a held-out score are demoted; without
    the stated metrics the table stays uncalibrated (core/calibration/thresholds.py)."""
    ds, trials = cohort
    few = [t for t in trials if t.spec.subject in ("S01", "S02")]
    heldout = {"knee_angle_r": {"mae_deg": 1.0, "cmae_deg": 0.8, "r": 0.99},
               "knee_angle_l": {"mae_deg": 1.1, "cmae_deg": 0.9, "r": 0.5, "r_unreliable": True}}
    prov = {"validation": "LOSO over 3 subjects", "metrics": {"mae_deg": 1.05, "subjects": 3},
            "dataset": "synthetic"}
    settings = FitSettings(align=False, search_frames=3000)
    res = fit_table(few, ds.skeleton, table_id="v", settings=settings, provenance=prov, heldout=heldout,
                    thresholds=ValidationThresholds(min_r=0.5))
    assert res.table.status == "validated" and res.table.is_clinical
    knee = next(j for j in res.table.joints if j.name == "knee")
    ch = next(c for c in knee.channels if c.name == "knee_angle")
    assert ch.role == "clinical"
    assert ch.heldout["l"]["r_unreliable"] == 1.0 and ch.heldout["r"]["mae_deg"] == 1.0
    assert ch.regime == "moderate"  # from the mean held-out r, 0.745
    announced = {c.name: c for c in res.table.channels}
    assert announced["knee_angle_r"].heldout_mae_deg == 1.0 and announced["knee_angle_r"].clinical
    assert not announced["hip_flexion_r"].clinical and announced["hip_flexion_r"].role == "informational"
    assert res.document["provenance"]["validation"] == "LOSO over 3 subjects"
    assert res.document["provenance"]["acceptance"]["clinical"] == ["knee_angle"]
    strict = fit_table(few, ds.skeleton, table_id="v", settings=settings, provenance=prov, heldout=heldout)
    assert strict.table.status == "uncalibrated"  # r 0.5 < 0.8 on the left: no channel passes
    partial = dict(prov)
    del partial["metrics"]
    res2 = fit_table(few, ds.skeleton, table_id="v", settings=settings, provenance=partial)
    assert res2.table.status == "uncalibrated"


# -- incomplete input ------------------------------------------------------------------------


def test_missing_reference_channel_is_skipped_and_invalid_frames_left_out(
        cohort: tuple[Any, list[Trial]]) -> None:
    ds, trials = cohort
    few = [t for t in trials if t.spec.subject in ("S01", "S02")]
    first = few[0]
    R = first.recording.R.copy()
    R[10:40, 2] = np.nan  # a segment the estimator lost for half a second
    few[0] = replace(first, recording=replace(first.recording, R=R),
                     reference={k: v for k, v in first.reference.items() if k != "hip_rotation_l"})
    res = fit_table(few, ds.skeleton, table_id="partial", settings=FitSettings(search_frames=4000))
    skipped = res.diagnostics["skipped"]
    assert [s["channel"] for s in skipped] == ["hip_rotation"]
    assert skipped[0]["trials"] == [first.spec.id] and "hip_rotation_l" in skipped[0]["reason"]
    names = {c.name for c in res.table.channels}
    assert "hip_rotation_r" not in names and "hip_flexion_l" in names
    assert res.document["provenance"]["skipped_channels"][0]["channel"] == "hip_rotation"


def test_recording_without_a_needed_segment_names_trial_and_segment(
        cohort: tuple[Any, list[Trial]]) -> None:
    ds, trials = cohort
    trial = trials[1]
    rec = trial.recording
    keep = [i for i, n in enumerate(rec.segments) if n != "syn_shank_l"]
    short = replace(rec, R=rec.R[:, keep], segments=tuple(rec.segments[i] for i in keep),
                    rest=None if rec.rest is None else rec.rest[keep])
    with pytest.raises(ValueError, match=rf"trial {trial.spec.id}: .*syn_shank_l.*knee_l"):
        fit_table([trials[0], replace(trial, recording=short)], ds.skeleton, table_id="x")


def test_travel_yaw_sign_and_offset_are_fitted_when_root_positions_exist(
        cohort: tuple[Any, list[Trial]]) -> None:
    ds, trials = cohort
    pelvis = ds.skeleton.roles["pelvis"]
    made = []
    for trial in [t for t in trials if t.spec.subject in ("S01", "S02")]:
        rec = trial.recording
        p = rec.segments.index(pelvis)
        forward = rec.R[:, p] @ np.asarray(ds.skeleton.pelvis_forward)
        heading = np.arctan2(forward[:, 0], forward[:, 2])  # world up +y: walk where the pelvis faces,
        drift = np.radians(10.0 * np.sin(1.3 * rec.t))  # but 10 degrees off, varying
        step = np.column_stack([np.sin(heading - drift), np.zeros_like(heading), np.cos(heading - drift)])
        root = np.cumsum(1.2 * step / 60.0, axis=0)
        up = (0.0, 1.0, 0.0)
        yaw = relative_yaw_deg_array(forward, travel_velocity_series(rec.t, root, PelvisSpec(), up), up, 0.3)
        reference = dict(reference_at(trial, rec.t, ds.shifts[trial.spec.id]))
        reference["pelvis_rotation"] = -yaw + 3.0
        made.append(replace(trial, recording=replace(rec, root=root), ref_time=rec.t.copy(),
                            reference=reference))
    res = fit_table(made, ds.skeleton, table_id="yaw", settings=FitSettings(align=False, search_frames=4000))
    joint = next(j for j in res.table.joints if j.name == "pelvis")
    ch = next(c for c in joint.channels if c.source == "travel_yaw")
    assert ch.sign[None] == -1 and ch.offset_deg == pytest.approx(3.0, abs=1e-6)
    assert "least squares" in res.diagnostics["pelvis_rotation"]
    assert res.shifts == dict.fromkeys(res.shifts, 0.0)


def test_fit_is_deterministic(cohort: tuple[Any, list[Trial]]) -> None:
    ds, trials = cohort
    few = [t for t in trials if t.spec.subject in ("S01", "S02")]
    settings = FitSettings(search_frames=3000, align=False)
    a = fit_table(few, ds.skeleton, table_id="d", settings=settings)
    b = fit_table(few, ds.skeleton, table_id="d", settings=settings)
    assert a.document == b.document
    c = fit_table(few, ds.skeleton, table_id="d", settings=replace(settings, seed=1))
    assert c.document != a.document  # another subsample for the search
