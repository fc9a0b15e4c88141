"""``python -m core.calibrate`` end to end on a small synthetic cohort (3 subjects x 2 trials x
5 s): fit with LOSO, evaluate, compare, and bad input."""

from __future__ import annotations

import csv
import io
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from core.calibration.cli import main, resolve_skeleton
from core.calibration.synthetic_dataset import make_synthetic_dataset
from core.tables import load_table

ROOT = Path(__file__).parents[2]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Any:
    return make_synthetic_dataset(tmp_path_factory.mktemp("cohort"), subjects=3, trials_per_subject=2,
                                  duration_s=5.0, seed=1)


def skeleton_arg(dataset: Any, tmp_path: Path) -> str:
    """The cohort's skeleton file (SYNTH is not a shipped body model)."""
    return str(dataset.directory / "skeleton.json")


def test_fit_with_loso_writes_a_validated_table_and_reports(dataset: Any, tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "fitted.json"
    sk = skeleton_arg(dataset, tmp_path)
    assert main(["fit", str(dataset.manifest), "--skeleton", sk, "--out", str(out), "--loso",
                 "--bootstrap", "500", "--estimator", "synthetic"]) == 0
    printed = capsys.readouterr().out
    assert "validated" in printed and "matched" in printed
    table = load_table(out, skeleton=resolve_skeleton(sk))
    assert table.status == "validated" and table.is_clinical
    metrics = table.provenance["metrics"]
    assert metrics["subjects"] == 3 and metrics["trials"] == 6 and metrics["folds"] == 3
    lo, hi = metrics["mae_15dof_ci95_deg"]
    assert lo <= metrics["mae_15dof_deg"] <= hi
    knee = {c.name: c for c in table.channels}["knee_angle_r"]
    assert knee.heldout_mae_deg is not None and knee.heldout_mae_deg < 10
    for name in ("fitted.loso.md", "fitted.loso.csv", "fitted.loso_trials.csv"):
        assert (tmp_path / name).is_file(), name
    md = (tmp_path / "fitted.loso.md").read_text(encoding="utf-8")
    assert "| knee_angle_r |" in md and "## Folds" in md


def test_evaluate_loso_writes_report_files(dataset: Any, tmp_path: Path) -> None:
    reports = tmp_path / "reports"
    assert main(["evaluate", str(dataset.manifest), "--loso", "--skeleton", skeleton_arg(dataset, tmp_path),
                 "--report-dir", str(reports), "--bootstrap", "300", "--seed", "3"]) == 0
    md = (reports / "report.md").read_text(encoding="utf-8")
    assert "Leave-one-subject-out" in md and "95% CI" in md
    rows = list(csv.DictReader(io.StringIO((reports / "report.csv").read_text(encoding="utf-8"))))
    names = {r["channel"] for r in rows}
    assert {"knee_angle_r", "hip_flexion_l", "mean_matched", "mean_clinical"} <= names
    assert all(int(r["n_trials"]) == 6 for r in rows if r["role"] == "clinical")
    if (reports / "report_by_activity.csv").exists():
        acts = {r["scope"] for r in csv.DictReader(io.StringIO(
            (reports / "report_by_activity.csv").read_text(encoding="utf-8")))}
        assert acts and "all" not in acts


def test_evaluate_and_compare_fixed_tables(dataset: Any, tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    sk = skeleton_arg(dataset, tmp_path)
    a = tmp_path / "a.json"
    assert main(["fit", str(dataset.manifest), "--skeleton", sk, "--out", str(a)]) == 0
    capsys.readouterr()
    assert main(["evaluate", str(dataset.manifest), "--table", str(a), "--skeleton", sk,
                 "--bootstrap", "200"]) == 0
    md = capsys.readouterr().out
    assert md.startswith("# Accuracy of table a") and "Fixed table" in md
    reports = tmp_path / "cmp"
    assert main(["compare", str(dataset.manifest), "--table", str(a), "--table", str(a), "--skeleton", sk,
                 "--bootstrap", "200", "--report-dir", str(reports)]) == 0
    assert "+0.00" in capsys.readouterr().out  # a table against itself
    assert (reports / "report.csv").read_text(encoding="utf-8").splitlines()[-1].startswith("mean_matched")
    assert "## A: a" in (reports / "report.md").read_text(encoding="utf-8")


def test_compare_two_estimators_on_the_same_trials(dataset: Any, tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    other = make_synthetic_dataset(tmp_path / "other", subjects=3, trials_per_subject=2, duration_s=5.0,
                                   seed=2)  # "another estimator": another body model, the same trials
    assert [t.id for t in other.trials] == [t.id for t in dataset.trials]
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    sk_a, sk_b = str(dataset.directory / "skeleton.json"), str(other.directory / "skeleton.json")
    assert main(["fit", str(dataset.manifest), "--skeleton", sk_a, "--out", str(a)]) == 0
    assert main(["fit", str(other.manifest), "--skeleton", sk_b, "--out", str(b)]) == 0
    capsys.readouterr()
    assert main(["compare", str(dataset.manifest), "--table", str(a), "--skeleton", sk_a,
                 "--against", str(other.manifest), "--table", str(b), "--skeleton-b", sk_b,
                 "--bootstrap", "200"]) == 0
    out = capsys.readouterr().out
    assert "## A: " in out and "## B: " in out and "95%" in out
    assert main(["compare", str(dataset.manifest), "--table", str(a), "--against", str(other.manifest)]) == 2
    assert "expected 2 --table, got 1" in capsys.readouterr().err


def test_bad_input_names_the_trial_and_field(dataset: Any, tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    specs = json.loads(json.dumps(_manifest_rows(dataset.manifest)))
    specs[1]["reference"] = str(tmp_path / "gone.mot")
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"trials": specs}), encoding="utf-8")
    sk = skeleton_arg(dataset, tmp_path)
    assert main(["evaluate", str(bad), "--loso", "--skeleton", sk]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and repr(specs[1]["trial"]) in err and "reference" in err
    assert main(["evaluate", str(dataset.manifest), "--skeleton", sk]) == 2
    assert "exactly one of --loso" in capsys.readouterr().err
    out = str(tmp_path / "x.json")
    assert main(["fit", str(dataset.manifest), "--skeleton", "NOBODY", "--out", out]) == 2
    assert "unknown skeleton 'NOBODY'" in capsys.readouterr().err
    assert main(["compare", str(dataset.manifest), "--table", "soma_gemx"]) == 2
    assert "give --table A --table B" in capsys.readouterr().err
    assert main(["evaluate", str(dataset.manifest), "--table", "soma_gemx"]) == 2  # SOMA table, SYNTH trials
    err = capsys.readouterr().err
    assert f"trial {dataset.trials[0].id!r}" in err and "lacks segment" in err


def _manifest_rows(path: Path) -> list[dict[str, str]]:
    """The cohort's manifest as JSON rows with absolute paths (CSV or JSON source)."""
    from core.calibration.trials import load_manifest

    out = []
    for s in load_manifest(path):
        row = {"trial": s.id, "subject": s.subject, "recording": str(s.recording),
               "reference": str(s.reference)}
        if s.activity:
            row["activity"] = s.activity
        out.append(row)
    return out


def test_module_entry_point_runs() -> None:
    out = subprocess.run([sys.executable, "-m", "core.calibration.cli", "evaluate", "missing.csv", "--table",
                          "soma_gemx"], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 2 and out.stderr.startswith("error: ")
