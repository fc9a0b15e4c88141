"""Clinical honesty of fitted tables: a table is ``validated`` only when its held-out (LOSO)
evaluation passes the thresholds (``core.calibration.thresholds``), a failing channel is demoted
to informational, and a hand-edited ``validated`` table with failing numbers does not load.

The fits run ``python -m core.calibration fit --loso`` on a small synthetic cohort (3 subjects x
2 trials x 3 s) with a one-joint template (soma_gemx's hip: three clinical channels), about 2 s
each.
"""

from __future__ import annotations

import copy
import csv
import io
import json
import math
from contextlib import redirect_stdout
from pathlib import Path
from typing import Any

import pytest

from core.calibration.cli import main
from core.calibration.fitting.acceptance import accept
from core.calibration.synthetic_dataset import make_synthetic_dataset
from core.calibration.thresholds import DEFAULT_THRESHOLDS, ValidationThresholds
from core.tables import (
    CALIBRATIONS_DIR,
    SchemaError,
    load_skeleton,
    load_table,
    parse_table,
    shipped_tables,
)

CLINICAL = ("hip_flexion", "hip_adduction", "hip_rotation")


class Fit:
    """One ``fit --loso`` run: exit status, console output, the written table's document."""

    def __init__(self, cohort: Path, manifest: Path, out: Path, *extra: str) -> None:
        self.skeleton = load_skeleton(cohort / "skeleton.json")
        buf = io.StringIO()
        with redirect_stdout(buf):
            self.code = main(["fit", str(manifest), "--skeleton", str(cohort / "skeleton.json"),
                              "--template", str(cohort / "template.json"), "--out", str(out),
                              "--loso", "--bootstrap", "0", *extra])
        self.stdout = buf.getvalue()
        self.path = out
        self.doc: dict[str, Any] = json.loads(out.read_text(encoding="utf-8"))

    def channel(self, name: str) -> dict[str, Any]:
        return next(c for j in self.doc["joints"] for c in j["channels"] if c["name"] == name)

    def edited(self, edit: Any) -> dict[str, Any]:
        doc = copy.deepcopy(self.doc)
        edit(doc)
        return doc


def _shuffled(manifest: Path) -> Path:
    """The same trials, each paired with the next trial's reference (another activity or subject)."""
    rows = list(csv.DictReader(io.StringIO(manifest.read_text(encoding="utf-8"))))
    refs = [r["reference"] for r in rows]
    for i, row in enumerate(rows):
        row["reference"] = refs[(i + 1) % len(rows)]
    out = manifest.with_name("shuffled.csv")
    with out.open("w", encoding="utf-8", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    return out


@pytest.fixture(scope="module")
def fits(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Fit]:
    root = tmp_path_factory.mktemp("thresholds")
    ds = make_synthetic_dataset(root / "cohort", subjects=3, trials_per_subject=2, duration_s=3.0, seed=1)
    template = json.loads((CALIBRATIONS_DIR / "soma_gemx.json").read_text(encoding="utf-8"))
    template["joints"] = [j for j in template["joints"] if j["name"] == "hip"]
    (ds.directory / "template.json").write_text(json.dumps(template), encoding="utf-8")
    d = ds.directory
    return {"correct": Fit(d, ds.manifest, root / "correct.json"),
            "shuffled": Fit(d, _shuffled(ds.manifest), root / "shuffled.json"),
            "strict": Fit(d, ds.manifest, root / "strict.json", "--max-mae", "1.5", "--min-r", "0.7")}


# -- the fit path ----------------------------------------------------------------------------


def test_a_fit_on_correctly_paired_trials_passes_and_is_validated(fits: dict[str, Fit]) -> None:
    fit = fits["correct"]
    assert fit.code == 0
    table = load_table(fit.path, skeleton=fit.skeleton)
    assert table.status == "validated" and table.is_clinical
    clinical = {c.name for c in table.channels if c.clinical}
    assert clinical == {f"{n}_{s}" for n in CLINICAL for s in ("r", "l")}
    acceptance = fit.doc["provenance"]["acceptance"]
    assert acceptance["thresholds"] == {"max_mae_deg": 5.0, "min_r": 0.8, "min_subjects": 3}
    assert acceptance["clinical"] == list(CLINICAL) and acceptance["demoted"] == []
    assert acceptance["evaluation"] == "adequate" and acceptance["status"] == "validated"
    for name in CLINICAL:
        assert fit.channel(name)["role"] == "clinical"
        for side in ("r", "l"):
            held = fit.channel(name)["heldout"][side]
            assert held["mae_deg"] < 5.0 - 1.0 and held["r"] >= 0.8 + 0.1  # with margins
            assert acceptance["channels"][f"{name}_{side}"] == {"channel": name, "pass": True, "reasons": []}
            assert f"pass  {name}_{side}" in fit.stdout
    assert "status validated: 3 clinical channel(s) pass, 0 demoted" in fit.stdout
    assert "MAE <= 5 deg and r >= 0.8 per channel, >= 3 held-out subjects" in fit.stdout


def test_wrongly_paired_references_are_not_validated_and_every_channel_is_demoted(
        fits: dict[str, Fit]) -> None:
    fit = fits["shuffled"]
    assert fit.code == 0  # the table is written, honestly labelled
    table = load_table(fit.path, skeleton=fit.skeleton)
    assert table.status == "uncalibrated" and not table.is_clinical
    assert not any(c.clinical for c in table.channels)
    acceptance = fit.doc["provenance"]["acceptance"]
    assert acceptance["clinical"] == [] and acceptance["demoted"] == list(CLINICAL)
    assert acceptance["reason"] == "no clinical channel passes the held-out thresholds"
    for name in CLINICAL:
        ch = fit.channel(name)
        assert ch["role"] == "informational" and "regime" not in ch
        assert "demoted to informational by the held-out thresholds" in ch["notes"]
        for side in ("r", "l"):
            r = ch["heldout"][side]["r"]
            assert r < 0.5, f"{name}_{side}: r {r} on wrong pairings"
            reasons = acceptance["channels"][f"{name}_{side}"]["reasons"]
            assert any(x.startswith(f"r {r:.4g} < 0.8") for x in reasons), reasons
            assert f"FAIL  {name}_{side}" in fit.stdout
        assert f"{name} demoted to informational" in fit.stdout
    rotation = fit.channel("hip_rotation")["heldout"]  # small range: the MAE alone would pass
    assert rotation["r"]["mae_deg"] < 5.0 - 1.0 and rotation["l"]["mae_deg"] < 5.0 - 1.0
    assert "NOT VALIDATED: no clinical channel passes" in fit.stdout
    assert "written as 'uncalibrated' and is not clinical" in fit.stdout


def test_overridden_thresholds_are_recorded_and_demote_only_the_failing_channel(
        fits: dict[str, Fit]) -> None:
    fit = fits["strict"]
    assert fit.code == 0
    acceptance = fit.doc["provenance"]["acceptance"]
    assert acceptance["thresholds"] == {"max_mae_deg": 1.5, "min_r": 0.7, "min_subjects": 3}
    flexion = fit.channel("hip_flexion")
    for side in ("r", "l"):  # the margins this test relies on
        assert flexion["heldout"][side]["mae_deg"] > 1.5 + 0.5
        assert all(fit.channel(n)["heldout"][side]["mae_deg"] < 1.5 - 0.4 for n in CLINICAL[1:])
    assert flexion["role"] == "informational"
    assert [fit.channel(n)["role"] for n in CLINICAL[1:]] == ["clinical", "clinical"]
    assert acceptance["demoted"] == ["hip_flexion"] and acceptance["clinical"] == list(CLINICAL[1:])
    mae = flexion["heldout"]["l"]["mae_deg"]
    assert acceptance["channels"]["hip_flexion_l"]["reasons"] == [f"MAE {mae:.4g} > 1.5 deg"]
    table = load_table(fit.path, skeleton=fit.skeleton)
    assert table.status == "validated"
    assert {c.name for c in table.channels if c.clinical} == {
        f"{n}_{s}" for n in CLINICAL[1:] for s in ("r", "l")}
    assert f"FAIL  hip_flexion_l          MAE {mae:.4g} > 1.5 deg -> hip_flexion demoted" in fit.stdout
    assert "status validated: 2 clinical channel(s) pass, 1 demoted to informational" in fit.stdout
    assert "MAE <= 1.5 deg and r >= 0.7" in fit.stdout


def test_threshold_options_need_loso_and_sane_values(fits: dict[str, Fit], tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    fit = fits["correct"]
    cohort = fit.path.parent / "cohort"
    args = ["fit", str(cohort / "manifest.csv"), "--skeleton", str(cohort / "skeleton.json"),
            "--out", str(tmp_path / "x.json")]
    assert main([*args, "--max-mae", "4"]) == 2
    assert "--max-mae and --min-r judge the held-out evaluation: add --loso" in capsys.readouterr().err
    assert main([*args, "--loso", "--min-r", "1.5"]) == 2
    assert "--min-r: min_r: expected a correlation in (-1, 1], got 1.5" in capsys.readouterr().err
    assert not (tmp_path / "x.json").exists()


# -- loading: a validated table must have earned it --------------------------------------------


def test_a_hand_edited_validated_table_with_failing_numbers_is_rejected(fits: dict[str, Fit]) -> None:
    correct, shuffled = fits["correct"], fits["shuffled"]

    def worse(doc: dict[str, Any]) -> None:
        next(c for j in doc["joints"] for c in j["channels"]
             if c["name"] == "hip_adduction")["heldout"]["l"]["mae_deg"] = 7.2

    field = r"joints\[0\] \(hip\)\.channels\[1\] \(hip_adduction\)\.heldout\.l"
    with pytest.raises(SchemaError, match=field + r": status 'validated' .*: MAE 7\.2 > 5 deg"):
        parse_table(correct.edited(worse), doc="edited.json", skeleton=correct.skeleton)

    def promoted(doc: dict[str, Any]) -> None:  # the wrong pairings' table, relabelled clinical
        doc["status"] = "validated"
        for j in doc["joints"]:
            for c in j["channels"]:
                if c["name"] in CLINICAL:
                    c["role"], c["regime"] = "clinical", "strong"

    field = r"edited\.json: joints\[0\] \(hip\)\.channels\[0\] \(hip_flexion\)\.heldout\.r"
    with pytest.raises(SchemaError, match=field + r": .*MAE [\d.]+ > 5 deg; r -?[\d.]+ < 0\.8"):
        parse_table(shuffled.edited(promoted), doc="edited.json", skeleton=shuffled.skeleton)
    parse_table(correct.edited(lambda d: None), doc="untouched.json", skeleton=correct.skeleton)


def test_the_recorded_thresholds_are_the_ones_a_validated_table_is_held_to(fits: dict[str, Fit]) -> None:
    fit = fits["strict"]  # hip flexion demoted at MAE > 1.5, though below the default 5

    def flexion_back(doc: dict[str, Any]) -> None:
        flexion = next(c for j in doc["joints"] for c in j["channels"] if c["name"] == "hip_flexion")
        flexion["role"], flexion["regime"] = "clinical", "strong"

    with pytest.raises(SchemaError, match=r"\(hip_flexion\)\.heldout\.r: .*MAE <= 1\.5 deg .*> 1\.5 deg"):
        parse_table(fit.edited(flexion_back), doc="t.json", skeleton=fit.skeleton)

    def loosened(doc: dict[str, Any]) -> None:
        doc["provenance"]["acceptance"]["thresholds"]["max_mae_deg"] = "lots"

    with pytest.raises(SchemaError,
                       match=r"provenance\.acceptance\.thresholds: max_mae_deg: expected a number"):
        parse_table(fit.edited(loosened), doc="t.json", skeleton=fit.skeleton)

    def two_subjects(doc: dict[str, Any]) -> None:
        doc["provenance"]["metrics"]["subjects"] = 2

    with pytest.raises(SchemaError, match=r"provenance\.metrics\.subjects: .*2 held-out subjects < 3"):
        parse_table(fit.edited(two_subjects), doc="t.json", skeleton=fit.skeleton)


def test_the_published_table_relabelled_validated_is_rejected_and_shipped_tables_load() -> None:
    tables = {name: load_table(name) for name in shipped_tables()}
    assert {"soma_gemx", "mediapipe_landmarks", "mhr_sam3d"} <= set(tables)
    # MediaPipe's tables (the rig's, the body fit's) rest on no multi-subject held-out evaluation
    assert not any(t.is_clinical for name, t in tables.items() if name.startswith("mediapipe"))
    soma = json.loads((CALIBRATIONS_DIR / "soma_gemx.json").read_text(encoding="utf-8"))
    soma["status"] = "validated"  # the paper's Table B1 numbers: pelvis_tilt r 0.491
    with pytest.raises(SchemaError, match=r"joints\[0\] \(pelvis\)\.channels\[0\] \(pelvis_tilt\)\.heldout: "
                                          r".*r 0\.491 < 0\.8"):
        parse_table(soma, doc="soma_gemx.json")


# -- the rule itself ---------------------------------------------------------------------------


def test_thresholds_judge_mae_and_r_inclusively_and_an_undefined_r_fails() -> None:
    t = DEFAULT_THRESHOLDS
    assert t == ValidationThresholds(max_mae_deg=5.0, min_r=0.8, min_subjects=3)
    assert t.channel_failures({"mae_deg": 5.0, "r": 0.8}) == []
    assert t.channel_failures({"mae_deg": 5.0 + 1e-6, "r": 0.95}) == ["MAE 5 > 5 deg"]
    assert t.channel_failures({"mae_deg": 1.0, "r": 0.8 - 1e-3, "r_unreliable": True}) == [
        "r 0.799 < 0.8 (reference range < 15 deg)"]
    assert t.channel_failures({"mae_deg": 1.0}) == ["r undefined (constant reference or prediction)"]
    assert t.channel_failures({"mae_deg": 1.0, "r": math.nan}) == [
        "r undefined (constant reference or prediction)"]
    assert t.channel_failures(None) == ["no held-out score"]
    assert t.evaluation_failures(3) == [] and t.evaluation_failures(2) == ["2 held-out subjects < 3"]
    assert "not stated" in t.evaluation_failures(None)[0]
    for bad in ({"max_mae_deg": 0.0}, {"min_r": 1.01}, {"min_r": math.nan}, {"min_subjects": 0}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            ValidationThresholds(**bad)
    with pytest.raises(ValueError, match=r"unknown threshold\(s\) \['max_mae'\]"):
        ValidationThresholds.from_mapping({"max_mae": 4})
    assert ValidationThresholds.from_mapping(t.as_dict()) == t


def _joint(sides: bool) -> dict[str, Any]:
    doc: dict[str, Any] = {"name": "knee", "channels": [
        {"name": "knee_angle", "role": "clinical", "regime": "strong", "notes": "fitted"},
        {"name": "knee_c1", "role": "informational"}]}
    if sides:
        doc["sides"] = ["r", "l"]
    return doc


def test_one_failing_side_demotes_the_pair_and_an_inadequate_evaluation_is_not_validated() -> None:
    good, bad = {"mae_deg": 2.0, "r": 0.95}, {"mae_deg": 2.0, "r": 0.5}
    prov = {"validation": "LOSO", "metrics": {"subjects": 3}}
    trunk = {"name": "trunk",
             "channels": [{"name": "lumbar_extension", "role": "clinical", "regime": "strong"}]}
    joints = [_joint(True), trunk]
    heldout = {"knee_angle_r": good, "knee_angle_l": bad, "lumbar_extension": good}
    result = accept(joints, heldout, prov)
    assert result.status == "validated"
    knee = result.joints[0]["channels"][0]
    assert knee["role"] == "informational" and "regime" not in knee
    assert knee["notes"] == ("fitted; demoted to informational by the held-out thresholds: "
                             "knee_angle_l r 0.5 < 0.8")
    assert result.joints[1]["channels"][0]["role"] == "clinical"
    assert joints[0]["channels"][0]["role"] == "clinical"  # the input is not modified
    assert result.record is not None and result.record["demoted"] == ["knee_angle"]
    few = accept(joints, heldout, {"validation": "LOSO", "metrics": {"subjects": 2}})
    assert few.status == "uncalibrated" and few.record is not None
    assert few.record["reason"] == few.record["evaluation"] == "2 held-out subjects < 3"
    assert accept(joints, None, None).status == "uncalibrated" and accept(joints, None, None).record is None
    unstated = accept(joints, heldout, None)
    assert unstated.status == "uncalibrated" and unstated.record is not None
    assert "no held-out evaluation stated" in unstated.record["reason"]
