"""The synthetic body model and cohort: a known truth table, the data it generates, determinism."""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Mapping
from dataclasses import fields, is_dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from core.calibration.synthetic_dataset import (
    CHANNEL_AXIS,
    LONG_AXIS,
    WORLD_AXES,
    SyntheticDataset,
    make_body,
    make_synthetic_dataset,
    make_truth_table,
    truth_document,
)
from core.calibration.trials import (
    Trial,
    align_trial,
    check_segments,
    load_manifest,
    load_trials,
    reference_at,
)
from core.extractor import extract_batch
from core.filters import FilterSpec
from core.io.recording import load_recording
from core.tables import Table, load_skeleton, load_table, parse_table

OFF = FilterSpec(kind="none")
SMALL = {"subjects": 3, "trials_per_subject": 3, "duration_s": 5.0}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> SyntheticDataset:
    return make_synthetic_dataset(tmp_path_factory.mktemp("synth"), seed=5, **SMALL)  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def trials(dataset: SyntheticDataset) -> list[Trial]:
    return load_trials(load_manifest(dataset.manifest))


def assert_close(a: Any, b: Any, path: str = "") -> None:
    """``a`` equals ``b`` field by field, floats to within 1e-12 (relative or absolute): for
    values computed again on load (normalised axes), which may differ in the last digit."""
    if is_dataclass(a) and not isinstance(a, type):
        assert type(a) is type(b), f"{path}: {type(a).__name__} != {type(b).__name__}"
        for f in fields(a):
            assert_close(getattr(a, f.name), getattr(b, f.name), f"{path}.{f.name}")
    elif isinstance(a, Mapping):
        assert isinstance(b, Mapping) and list(a) == list(b), f"{path}: keys {list(a)} != {list(b)}"
        for key in a:
            assert_close(a[key], b[key], f"{path}[{key!r}]")
    elif isinstance(a, list | tuple):
        assert isinstance(b, list | tuple) and len(a) == len(b), f"{path}: {a!r} != {b!r}"
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_close(x, y, f"{path}[{i}]")
    elif isinstance(a, float) and not isinstance(b, bool):
        assert b == pytest.approx(a, rel=1e-12, abs=1e-12), f"{path}: {a!r} != {b!r}"
    else:
        assert a == b, f"{path}: {a!r} != {b!r}"


def errors(trial: Trial, table: Table, shift: float) -> dict[str, np.ndarray]:
    """Extracted minus reference (at ``t + shift``), per reference channel the table has and
    defines somewhere (pelvis_rotation is undefined unless walking)."""
    rec = trial.recording
    out = extract_batch(table, rec.R, rec.t, segments=rec.segments, root=rec.root, rest=rec.rest, filter=OFF)
    names = [c.name for c in out.channels]
    ref = reference_at(trial, rec.t, shift)
    diff = {n: out.angles[:, names.index(n)] - v for n, v in ref.items() if n in names}
    return {n: e for n, e in diff.items() if np.isfinite(e).any()}


def test_truth_table_round_trips_through_parse_table(dataset: SyntheticDataset) -> None:
    table, skeleton = make_truth_table(seed=3)
    back = parse_table(json.loads(json.dumps(truth_document(seed=3))), skeleton=skeleton)
    # loading normalises the axes again: equal to the last few digits, not bit for bit
    assert_close(back.joints, table.joints)
    assert back.id == table.id == "synth_truth"
    skel = load_skeleton(dataset.directory / "skeleton.json")
    assert_close(skel, dataset.skeleton)
    assert skel.body_model == "SYNTH" and skel.rest_pose == "from_stream"
    assert_close(load_table(dataset.directory / "truth.json", skeleton=skel).joints, dataset.truth.joints)
    # the same generator on the same seed runs the same operations: bit for bit
    assert make_truth_table(seed=5)[0].joints == dataset.truth.joints


@pytest.mark.parametrize("long_axis_twist", [False, True])
def test_truth_table_follows_its_recipe(long_axis_twist: bool) -> None:
    soma = load_table("soma_gemx")
    body = make_body(seed=2)
    table, skeleton = make_truth_table(seed=2, max_tilt_deg=8.0, long_axis_twist=long_axis_twist)
    assert [(c.name, c.role, c.side) for c in table.channels] == [
        (c.name, c.role, c.side) for c in soma.channels]
    (yaw,) = [c for j in table.joints for c in j.channels if c.source == "travel_yaw"]
    assert yaw.name == "pelvis_rotation" and abs(yaw.offset_deg) <= 5
    assert set(skeleton.roles) == set(soma.skeleton.roles) and skeleton.up == (0.0, 1.0, 0.0)
    assert len(set(skeleton.roles.values()) | set(body.segments)) == len(body.segments) > 12
    cos_tilt = np.cos(np.radians(8.0))
    flexion_components = set()
    for joint in table.joints:
        frame = joint.parent[joint.sides[0]] or joint.child[joint.sides[0]]
        R = body.rest[body.index(frame)]
        axes = np.array([joint.e1, joint.e2, joint.e3])
        chans = [c for c in joint.channels if c.source == "components"]
        A = np.array([c.weights for c in chans])
        if len(chans) == 3:
            assert np.linalg.cond(A) < 4.0
        for ch in chans:
            comp = int(np.argmax(np.abs(ch.weights)))
            assert ch.component == comp
            anat = R.T @ np.array(WORLD_AXES[CHANNEL_AXIS[ch.name]])
            assert abs(axes[comp] @ anat) >= cos_tilt - 1e-6, (joint.name, ch.name)  # tilted <= 8 degrees
            if ch.role == "clinical":
                assert 0.8 <= abs(ch.weights[comp]) <= 1.2 and abs(ch.offset_deg) <= 20
                assert sorted(np.abs(ch.weights))[1] <= 0.12
                if joint.sides != (None,):
                    mirror = 1 if CHANNEL_AXIS[ch.name] == "M" else -1
                    assert ch.sign["l"] == mirror * ch.sign["r"]
            if CHANNEL_AXIS[ch.name] == "M":
                flexion_components.add(comp)
        if long_axis_twist:
            long = R.T @ np.array(WORLD_AXES[LONG_AXIS.get(joint.name, "V")])
            assert abs(axes[0] @ long) >= cos_tilt - 1e-6
    assert len(flexion_components) > 1  # phase 1 must find which component carries flexion


def test_manifest_lists_every_trial(dataset: SyntheticDataset, trials: list[Trial]) -> None:
    assert load_manifest(dataset.manifest) == list(dataset.trials)
    assert [t.spec.id for t in trials] == ["S01_walking1", "S01_squats1", "S01_sit_to_stand1",
                                          "S02_walking1", "S02_squats1", "S02_sit_to_stand1",
                                          "S03_walking1", "S03_squats1", "S03_sit_to_stand1"]
    assert set(dataset.shifts) == {t.spec.id for t in trials}
    assert all(abs(s) <= 0.1 for s in dataset.shifts.values()) and len(set(dataset.shifts.values())) == 9
    for trial in trials:
        check_segments(trial, dataset.skeleton)
        rec = trial.recording
        assert rec.n_frames == 300 and len(trial.ref_time) == 501 and rec.body_model == "SYNTH"
        assert all(c.name in trial.reference for c in dataset.truth.channels if c.role == "clinical")
    radians = [t.spec.id for t in trials if "inDegrees=no" in t.spec.reference.read_text(encoding="utf-8")]
    assert radians == ["S01_sit_to_stand1", "S02_sit_to_stand1", "S03_sit_to_stand1"]


def test_extraction_matches_the_reference_at_the_true_shift(dataset: SyntheticDataset,
                                                            trials: list[Trial]) -> None:
    noise = dataset.noise_deg
    for trial in trials:
        shift = dataset.shifts[trial.spec.id]
        own = errors(trial, dataset.subject_tables[trial.spec.subject], shift)
        for name, e in own.items():
            assert np.sqrt(np.nanmean(e**2)) < 2 * noise, (trial.spec.id, name)
        assert np.isnan(own["knee_angle_r"]).sum() <= 0.1 * 60 + 1  # only frames shifted out
        unshifted = errors(trial, dataset.subject_tables[trial.spec.subject], 0.0)["knee_angle_r"]
        assert np.nanmean(unshifted**2) > np.nanmean(own["knee_angle_r"] ** 2)
        # the cohort's table: subjects deviate from it by up to 1 degree of axis tilt and offset
        truth = errors(trial, dataset.truth, shift)
        assert np.median([np.sqrt(np.nanmean(e**2)) for e in truth.values()]) < 3 * noise


def test_without_noise_and_subject_variation_the_truth_is_exact(tmp_path: Path) -> None:
    ds = make_synthetic_dataset(tmp_path, subjects=1, trials_per_subject=3, duration_s=3.0, noise_deg=0.0,
                                subject_tilt_deg=0.0, subject_offset_deg=0.0, seed=1, float32=False)
    for trial in load_trials(list(ds.trials)):
        found = errors(trial, ds.truth, ds.shifts[trial.spec.id])
        assert ("pelvis_rotation" in found) == (trial.spec.activity == "walking")
        for name, e in found.items():
            assert np.nanmax(np.abs(e)) < 0.1, (trial.spec.id, name)  # linear resampling of 100 Hz only


def test_reference_curves_are_in_clinical_ranges(trials: list[Trial]) -> None:
    limits = {"knee_angle": (-5, 125), "hip_flexion": (-25, 105), "ankle_angle": (-25, 30),
              "arm_flex": (-35, 95), "elbow_flex": (0, 50)}
    for trial in trials:
        for name, v in trial.reference.items():
            base = name[:-2] if name[-2:] in ("_r", "_l") else name
            if name.startswith("pelvis_t") and base not in ("pelvis_tilt",):
                assert np.abs(v).max() < 10, name  # metres
                continue
            lo, hi = limits.get(base, (-20, 20))
            assert lo <= v.min() and v.max() <= hi, (trial.spec.id, name, v.min(), v.max())
        knee = trial.reference["knee_angle_r"]
        if trial.spec.activity == "walking":
            assert 40 < knee.max() < 70 and knee.min() < 10
        else:
            assert 70 < knee.max() <= 120
        assert np.ptp(trial.reference["hip_flexion_l"]) > 30


def test_align_trial_recovers_the_true_shifts(dataset: SyntheticDataset, trials: list[Trial]) -> None:
    for trial in trials:
        found = align_trial(trial, dataset.skeleton)
        assert found == pytest.approx(dataset.shifts[trial.spec.id], abs=2e-3), trial.spec.id


def test_deterministic_for_a_seed(tmp_path: Path, dataset: SyntheticDataset) -> None:
    again = make_synthetic_dataset(tmp_path / "again", seed=5, **SMALL)  # type: ignore[arg-type]
    other = make_synthetic_dataset(tmp_path / "other", seed=6, **SMALL)  # type: ignore[arg-type]
    assert again.shifts == dataset.shifts and again.truth.joints == dataset.truth.joints
    assert again.manifest.read_text(encoding="utf-8") == dataset.manifest.read_text(encoding="utf-8")
    for a, b in zip(again.trials, dataset.trials, strict=True):
        assert a.reference.read_text(encoding="utf-8") == b.reference.read_text(encoding="utf-8")
        np.testing.assert_array_equal(load_recording(a.recording).R, load_recording(b.recording).R)
    assert other.truth.joints != dataset.truth.joints and other.shifts != dataset.shifts
    assert not np.array_equal(load_recording(other.trials[0].recording).R,
                              load_recording(dataset.trials[0].recording).R)


def test_bad_arguments_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="rate_hz: expected a positive number"):
        make_synthetic_dataset(tmp_path, rate_hz=0.0)
    with pytest.raises(ValueError, match="activity 'jumps'"):
        make_synthetic_dataset(tmp_path, subjects=1, trials_per_subject=1, activities=("jumps",))


def test_full_size_generation_time(tmp_path: Path) -> None:
    """9 subjects x 10 trials x 20 s at 60 Hz: printed, not asserted (run with -s to see it)."""
    start = time.perf_counter()
    ds = make_synthetic_dataset(tmp_path / "full")
    elapsed = time.perf_counter() - start
    size = sum(p.stat().st_size for p in ds.directory.rglob("*") if p.is_file())
    print(f"\nsynthetic dataset 9 x 10 x 20 s: {elapsed:.1f} s, {size / 1e6:.0f} MB")
    assert len(ds.trials) == 90
    shutil.rmtree(ds.directory)
