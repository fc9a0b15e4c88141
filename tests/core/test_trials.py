"""Calibration inputs: manifests, trials (degrees/radians), resampling and the time alignment."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from core.calibration.trials import (
    Trial,
    TrialError,
    TrialSpec,
    align_trial,
    alignment_predictors,
    check_segments,
    find_shift,
    load_manifest,
    load_trial,
    load_trials,
    reference_at,
)
from core.io.motfile import write_mot
from core.io.recording import Recording, save_recording
from core.rotations import matrix_from_axis_angle
from core.tables import parse_skeleton

rng = np.random.default_rng(11)
ROLES = {"pelvis": "p", "chest": "c", "upper_leg_l": "ul", "upper_leg_r": "ur", "lower_leg_l": "ll",
         "lower_leg_r": "lr", "foot_l": "fl", "foot_r": "fr", "upper_arm_l": "al", "upper_arm_r": "ar",
         "forearm_l": "whl", "forearm_r": "whr"}
SEGMENTS = tuple(ROLES.values())
SKELETON = parse_skeleton({"format": "skeleton", "format_version": 1, "body_model": "TEST", "up": [0, 1, 0],
                           "pelvis_forward": [0, 0, 1], "rest_pose": "identity", "roles": ROLES})


def gait(t: np.ndarray, k: int = 0) -> np.ndarray:
    """A smooth gait-like curve (degrees), different for each ``k``."""
    f = 0.9 + 0.05 * k
    out: np.ndarray = (25 + 30 * np.sin(2 * np.pi * f * t + k) + 8 * np.sin(4 * np.pi * f * t + 2 * k)
                       + 3 * np.sin(6 * np.pi * f * t + 0.5))
    return out


def write_trial(folder: Path, name: str = "t1", *, shift: float = 0.0, radians: bool = False,
                segments: tuple[str, ...] = SEGMENTS, duration: float = 4.0) -> tuple[Path, Path]:
    """A recording whose right knee flexes by ``gait(t + shift)`` about x, and its reference."""
    t = np.arange(round(duration * 60)) / 60
    R = np.broadcast_to(np.eye(3), (len(t), len(segments), 3, 3)).copy()
    if "lr" in segments:
        knee = np.radians(gait(t + shift))
        R[:, segments.index("lr")] = matrix_from_axis_angle(np.array([1.0, 0, 0]), knee)
    rec = folder / f"{name}.npz"
    save_recording(rec, Recording(R=R, t=t, segments=segments))
    tr = np.arange(round(duration * 100) + 1) / 100
    cols = {"knee_angle_r": gait(tr), "hip_flexion_r": 10 + 0 * tr, "pelvis_tx": 1.2 * tr}
    data = np.stack(list(cols.values()), axis=-1)
    if radians:
        data[:, :2] = np.radians(data[:, :2])
    mot = folder / f"{name}.mot"
    write_mot(mot, tr, data, list(cols))
    if radians:
        text = mot.read_text(encoding="utf-8")
        mot.write_text(text.replace("inDegrees=yes", "inDegrees=no"), encoding="utf-8")
    return rec, mot


def spec(rec: Path, mot: Path, tid: str = "t1") -> TrialSpec:
    return TrialSpec(id=tid, subject="S1", recording=rec, reference=mot)


# -- manifests -------------------------------------------------------------------------------


def test_csv_manifest_resolves_relative_paths_and_optional_columns(tmp_path: Path) -> None:
    (tmp_path / "data").mkdir()
    for n in ("a.npz", "a.mot", "b.npz", "b.mot"):
        (tmp_path / "data" / n).write_text("", encoding="utf-8")
    absolute = (tmp_path / "data" / "b.mot").resolve()
    path = tmp_path / "m.csv"
    path.write_text("subject,trial,recording,reference,camera,activity\n"
                    "S2,S2_walk1,data/a.npz,data/a.mot,Cam1,walking\n"
                    f"S3, S3_squat1 ,data/b.npz,{absolute},,\n\n", encoding="utf-8")
    a, b = load_manifest(path)
    assert a == TrialSpec(id="S2_walk1", subject="S2", recording=tmp_path.resolve() / "data" / "a.npz",
                          reference=tmp_path.resolve() / "data" / "a.mot", activity="walking", camera="Cam1")
    assert b.id == "S3_squat1" and b.activity is None and b.camera is None and b.reference == absolute
    minimal = tmp_path / "min.csv"
    minimal.write_text("trial,subject,recording,reference\nx,S1,data/a.npz,data/a.mot\n", encoding="utf-8")
    assert load_manifest(minimal)[0].activity is None


def test_json_manifest(tmp_path: Path) -> None:
    for n in ("a.npz", "a.mot"):
        (tmp_path / n).write_text("", encoding="utf-8")
    path = tmp_path / "m.json"
    path.write_text(json.dumps({"description": "test", "trials": [
        {"trial": "a", "subject": 2, "recording": "a.npz", "reference": "a.mot", "activity": "squats",
         "camera": None}]}), encoding="utf-8")
    (only,) = load_manifest(path)
    assert only.subject == "2" and only.activity == "squats" and only.camera is None
    assert only.recording == tmp_path.resolve() / "a.npz"


@pytest.mark.parametrize(("name", "text", "message"), [
    ("m.csv", "trial,subject,recording\nx,S1,a.npz\n",
     r"m\.csv: line 1: header: expected the columns \['trial', 'subject', 'recording', 'reference'\]"),
    ("m.csv", "trial,subject,recording,reference,notes\nx,S1,a.npz,a.mot,hi\n", r"got \[.*'notes'\]"),
    ("m.csv", "trial,subject,recording,reference\nx,,a.npz,a.mot\n",
     r"m\.csv: line 2: subject: expected a non-empty value"),
    ("m.csv", "trial,subject,recording,reference\nx,S1,a.npz\n", r"m\.csv: line 2: expected 4 values"),
    ("m.csv", "trial,subject,recording,reference\nx,S1,a.npz,a.mot\ny,S1,a.npz,a.mot\nx,S2,a.npz,a.mot\n",
     r"m\.csv: line 4 \(trial 'x'\): trial: duplicate id, first given at line 2"),
    ("m.csv", "trial,subject,recording,reference\nx,S1,a.npz,missing.mot\n",
     r"m\.csv: line 2 \(trial 'x'\): reference: no such file '.*missing\.mot'"),
    ("m.csv", "trial,subject,recording,reference\n", r"m\.csv: expected at least one trial"),
    ("m.json", '{"trials": [{"trial": "x", "subject": "S1", "recording": "a.npz", "referense": "a.mot"}]}',
     r"m\.json: trials\[0\]: unknown field\(s\) \['referense'\]"),
    ("m.json", '{"trials": [{"trial": "x", "subject": "S1", "recording": 3, "reference": "a.mot"}]}',
     r"m\.json: trials\[0\]: recording: expected a string, got 3"),
    ("m.json", '{"trials": [{"trial": "x", "subject": "S1", "recording": "a.npz"}]}',
     r"m\.json: trials\[0\]: reference: expected a non-empty value"),
    ("m.json", '[]', r"m\.json: expected an object \{\"trials\": \[\.\.\.\]\}"),
    ("m.txt", "", r"m\.txt: expected a \.csv or \.json manifest"),
])
def test_manifest_errors_name_file_row_and_field(tmp_path: Path, name: str, text: str, message: str) -> None:
    for n in ("a.npz", "a.mot"):
        (tmp_path / n).write_text("", encoding="utf-8")
    (tmp_path / name).write_text(text, encoding="utf-8")
    with pytest.raises(TrialError, match=message):
        load_manifest(tmp_path / name)


def test_manifest_can_skip_the_file_check(tmp_path: Path) -> None:
    (tmp_path / "m.csv").write_text("trial,subject,recording,reference\nx,S1,a.npz,a.mot\n", encoding="utf-8")
    assert load_manifest(tmp_path / "m.csv", check_files=False)[0].recording == tmp_path.resolve() / "a.npz"


# -- trials ----------------------------------------------------------------------------------


def test_load_trial_converts_radians_but_not_translations(tmp_path: Path) -> None:
    deg = load_trial(spec(*write_trial(tmp_path, "deg")))
    rad = load_trial(spec(*write_trial(tmp_path, "rad", radians=True)))
    for name in ("knee_angle_r", "hip_flexion_r", "pelvis_tx"):
        np.testing.assert_allclose(rad.reference[name], deg.reference[name], atol=1e-4)  # 6 decimals of rad
    np.testing.assert_allclose(deg.reference["pelvis_tx"], 1.2 * deg.ref_time, atol=1e-6)  # metres
    assert deg.reference["knee_angle_r"].max() > 40  # degrees
    assert deg.recording.n_frames == 240 and len(deg.ref_time) == 401
    both = load_trials([spec(*write_trial(tmp_path, "deg"), tid="a"),
                        spec(*write_trial(tmp_path, "rad", radians=True), tid="b")])
    assert [t.spec.id for t in both] == ["a", "b"]


def test_missing_coordinate_names_trial_file_and_coordinate(tmp_path: Path) -> None:
    with pytest.raises(TrialError, match=r"trial 't1': t1\.mot: missing coordinate\(s\) \['ankle_angle_r'\]"):
        load_trial(spec(*write_trial(tmp_path)), coordinates=["knee_angle_r", "ankle_angle_r"])


def test_duplicate_trial_ids_are_refused(tmp_path: Path) -> None:
    s = spec(*write_trial(tmp_path))
    with pytest.raises(TrialError, match=r"duplicate trial id\(s\) \['t1'\]"):
        load_trials([s, s])


def test_mismatched_reference_lengths(tmp_path: Path) -> None:
    rec, mot = write_trial(tmp_path)
    text = mot.read_text(encoding="utf-8")
    mot.write_text(text.replace("nRows=401", "nRows=400"), encoding="utf-8")
    with pytest.raises(TrialError, match=r"trial 't1': t1\.mot: header nRows=400 but the file has 401 rows"):
        load_trial(spec(rec, mot))
    lines = text.splitlines()
    lines[10] = "\t".join(lines[10].split("\t")[:-1])
    mot.write_text("\n".join(lines) + "\n", encoding="utf-8")
    with pytest.raises(TrialError, match=r"trial 't1': t1\.mot: line 11: expected 4 values, got 3"):
        load_trial(spec(rec, mot))
    good = load_trial(spec(*write_trial(tmp_path, "ok")))
    with pytest.raises(TrialError, match=r"trial 't1': ok\.mot: knee_angle_r: expected \[M\] = \[401\]"):
        Trial(spec=good.spec, recording=good.recording, ref_time=good.ref_time,
              reference={"knee_angle_r": good.reference["knee_angle_r"][:-1]})


def test_non_increasing_times_are_refused(tmp_path: Path) -> None:
    rec, mot = write_trial(tmp_path)
    lines = mot.read_text(encoding="utf-8").splitlines()
    lines[20] = lines[19]
    mot.write_text("\n".join(lines) + "\n", encoding="utf-8")
    with pytest.raises(TrialError, match=r"t1\.mot: time: expected strictly increasing times; row 13"):
        load_trial(spec(rec, mot))
    t = np.array([0.0, 0.1, 0.1])
    save_recording(tmp_path / "bad.npz", Recording(R=np.broadcast_to(np.eye(3), (3, 1, 3, 3)).copy(), t=t,
                                                   segments=("p",)))
    with pytest.raises(TrialError, match=r"trial 't1': bad\.npz: t: expected strictly increasing times"):
        load_trial(spec(tmp_path / "bad.npz", write_trial(tmp_path, "x")[1]))


def test_recording_and_reference_must_overlap(tmp_path: Path) -> None:
    rec, _ = write_trial(tmp_path)
    mot = tmp_path / "late.mot"
    write_mot(mot, 100 + np.arange(10) / 100, np.zeros((10, 1)), ["knee_angle_r"])
    with pytest.raises(TrialError, match="do not overlap in time"):
        load_trial(spec(rec, mot))


def test_check_segments_names_trial_and_missing_segments(tmp_path: Path) -> None:
    trial = load_trial(spec(*write_trial(tmp_path)))
    check_segments(trial, SKELETON)
    short = load_trial(spec(*write_trial(tmp_path, "short", segments=(*SEGMENTS[:-2], "head")), tid="s"))
    with pytest.raises(TrialError, match=r"trial 's': short\.npz: recording lacks segment\(s\) "
                                         r"\['whl', 'whr'\] \(roles \['forearm_l', 'forearm_r'\]\) "
                                         r"that the TEST skeleton needs"):
        check_segments(short, SKELETON)
    from_stream = parse_skeleton({"format": "skeleton", "format_version": 1, "body_model": "TEST",
                                  "up": [0, 1, 0], "pelvis_forward": [0, 0, 1], "rest_pose": "from_stream",
                                  "roles": ROLES})
    with pytest.raises(TrialError, match=r"rest: the TEST skeleton takes its rest pose from the stream"):
        check_segments(trial, from_stream)


def test_reference_at_interpolates_linearly_and_is_nan_outside(tmp_path: Path) -> None:
    trial = load_trial(spec(*write_trial(tmp_path)))
    t = np.array([-0.01, 0.0, 0.123, 1.005, 3.99, 4.0, 4.001])
    out = reference_at(trial, t, shift_s=0.0)
    np.testing.assert_allclose(out["pelvis_tx"][1:-1], 1.2 * t[1:-1], atol=1e-6)  # linear: exact
    assert np.isnan(out["pelvis_tx"][[0, -1]]).all()
    shifted = reference_at(trial, t, shift_s=0.5, coordinates=["pelvis_tx"])
    assert list(shifted) == ["pelvis_tx"]
    np.testing.assert_allclose(shifted["pelvis_tx"][:4], 1.2 * (t[:4] + 0.5), atol=1e-6)
    assert np.isnan(shifted["pelvis_tx"][4:]).all()
    with pytest.raises(TrialError, match=r"no reference coordinate\(s\) \['nope'\]"):
        reference_at(trial, t, coordinates=["nope"])


# -- alignment -------------------------------------------------------------------------------


def shifted_pairs(shift: float, noise: float, *, duration: float = 8.0
                  ) -> tuple[np.ndarray, list[np.ndarray], np.ndarray, list[np.ndarray]]:
    """Predictors at 60 Hz built from the curves at ``t + shift``; targets at 100 Hz unshifted."""
    t = np.arange(round(duration * 60)) / 60
    tr = np.arange(round(duration * 100) + 1) / 100
    preds, targets = [], []
    for k in range(3):
        mix = rng.normal(size=3)
        P = np.outer(gait(t + shift, k), mix)  # [T, 3]
        P[:, 0] += 0.3 * gait(t + shift, k + 5)  # a second signal the fit must ignore
        P += noise * rng.normal(size=P.shape)
        preds.append(P)
        targets.append(2.0 * gait(tr, k) - 7.0)  # other scale and offset: the fit absorbs both
    return t, preds, tr, targets


@pytest.mark.parametrize("shift", [0.037, -0.0123, 0.0, 0.2468])
@pytest.mark.parametrize("noise", [0.0, 1.0])
def test_find_shift_recovers_sub_frame_shifts(shift: float, noise: float) -> None:
    t, preds, tr, targets = shifted_pairs(shift, noise)
    found = find_shift(t, preds, tr, targets)
    assert found == pytest.approx(shift, abs=2e-3)
    if noise == 0.0:
        assert found == pytest.approx(shift, abs=3e-4)


def test_find_shift_one_angle_per_pair_and_nan_frames() -> None:
    t = np.arange(480) / 60
    tr = np.arange(801) / 100
    pred = gait(t + 0.037) + rng.normal(size=len(t))
    pred[100:130] = np.nan
    target = gait(tr)
    target[300:320] = np.nan
    assert find_shift(t, [pred], tr, [target], window_s=0.3) == pytest.approx(0.037, abs=2e-3)


def test_find_shift_is_not_rewarded_for_pushing_frames_out() -> None:
    # the reference covers only the middle of the recording: any shift loses frames
    t = np.arange(600) / 60
    tr = 3 + np.arange(401) / 100
    pred = gait(t - 0.05)
    assert find_shift(t, [pred], tr, [gait(tr)], window_s=0.5) == pytest.approx(-0.05, abs=1e-3)


def test_find_shift_errors() -> None:
    t = np.arange(100) / 60
    tr = np.arange(200) / 100
    with pytest.raises(ValueError, match="as many predictors as targets"):
        find_shift(t, [gait(t)], tr, [])
    with pytest.raises(ValueError, match=r"predictors\[0\]: expected \[T\] or \[T, P\] with T = 100"):
        find_shift(t, [gait(t)[:50]], tr, [gait(tr)])
    with pytest.raises(ValueError, match=r"targets\[0\]: expected \[M\] = \[200\]"):
        find_shift(t, [gait(t)], tr, [gait(tr)[:10]])
    with pytest.raises(ValueError, match="strictly increasing"):
        find_shift(t[::-1], [gait(t)], tr, [gait(tr)])
    with pytest.raises(ValueError, match="no shift within"):
        find_shift(t, [gait(t)], tr + 100, [gait(tr)])
    assert find_shift(t, [gait(t)], tr, [gait(tr)], window_s=0.0) == 0.0


def test_align_trial_from_rotations(tmp_path: Path) -> None:
    trial = load_trial(spec(*write_trial(tmp_path, shift=0.0437)))
    preds = alignment_predictors(trial, SKELETON)
    assert list(preds) == ["knee_angle_r", "hip_flexion_r"] and preds["knee_angle_r"].shape == (240, 3)
    assert np.abs(preds["knee_angle_r"][:, 0] - gait(trial.recording.t + 0.0437)).max() < 1e-9
    assert align_trial(trial, SKELETON, coordinates=["knee_angle_r"]) == pytest.approx(0.0437, abs=1e-3)
    assert math.isfinite(align_trial(trial, SKELETON))
