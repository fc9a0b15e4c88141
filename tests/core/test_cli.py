"""``python -m core.extract`` end to end, read back by OpenSim's own parsers."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import opensim
import pytest

from core.extract import main
from core.extractor import extract_batch
from core.filters import FilterSpec
from core.io.motfile import MotionFileError, read_mot
from core.io.recording import load_recording
from core.tables import load_table

ROOT = Path(__file__).parents[2]
EXAMPLE = ROOT / "examples" / "squat_soma.npz"


def test_mot_output_is_valid_for_opensim(tmp_path: Path) -> None:
    out = tmp_path / "angles.mot"
    assert main([str(EXAMPLE), "--table", "soma_gemx", "--out", str(out), "--quiet"]) == 0
    lines = out.read_text(encoding="utf-8").splitlines()
    assert lines[:6] == ["Coordinates", "version=1", "nRows=300", "nColumns=37", "inDegrees=yes",
                         "endheader"]
    table = opensim.TimeSeriesTable(str(out))
    assert table.getNumRows() == 300 and table.getNumColumns() == 36
    labels = list(table.getColumnLabels())
    assert labels[:3] == ["pelvis_tilt", "pelvis_list", "pelvis_rotation"]
    assert table.getTableMetaDataAsString("inDegrees") == "yes"
    knee = table.getDependentColumn("knee_angle_r").to_numpy()
    ours = read_mot(out)
    np.testing.assert_allclose(knee, ours.column("knee_angle_r"), atol=1e-6)
    assert 80 < np.nanmax(knee) < 100  # three squats to about 95 degrees
    np.testing.assert_allclose(np.asarray(table.getIndependentColumn()), ours.time, atol=1e-9)


def test_legacy_storage_reader_accepts_a_nan_free_file(tmp_path: Path) -> None:
    rec = load_recording(EXAMPLE)
    series = extract_batch(load_table("soma_gemx"), rec.R, rec.t, segments=rec.segments, rest=rec.rest)
    keep = [i for i, c in enumerate(series.channels) if c.name != "pelvis_rotation"]
    from core.io.motfile import write_mot

    out = tmp_path / "nonan.mot"
    write_mot(out, series.t, series.angles[:, keep], [series.channels[i].name for i in keep])
    storage = opensim.Storage(str(out))
    assert storage.getSize() == 300 and storage.isInDegrees()


def test_csv_and_no_filter(tmp_path: Path) -> None:
    out = tmp_path / "angles.csv"
    assert main([str(EXAMPLE), "--table", "soma_gemx", "--out", str(out), "--no-filter", "--quiet"]) == 0
    data = np.genfromtxt(out, delimiter=",", names=True)
    rec = load_recording(EXAMPLE)
    raw = extract_batch(load_table("soma_gemx"), rec.R, rec.t, segments=rec.segments, rest=rec.rest,
                        filter=FilterSpec(kind="none"))
    k = [c.name for c in raw.channels].index("hip_flexion_l")
    np.testing.assert_allclose(data["hip_flexion_l"], raw.angles[:, k], atol=1e-6)
    assert np.isnan(data["pelvis_rotation"]).all()  # standing still: undefined, written empty


def test_summary_labels_synthetic_input_and_status(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main([str(EXAMPLE), "--table", "soma_gemx", "--out", str(tmp_path / "a.mot")]) == 0
    text = capsys.readouterr().out
    assert "300 frames, 300 valid, 0 rejected" in text
    assert "SYNTHETIC INPUT" in text and "(published): clinical channels 25 of 36" in text


@pytest.mark.parametrize(("args", "message"), [
    (["--table", "nope"], "no table 'nope'"),
    (["--table", "soma_gemx", "--out", "x.txt"], "expected a .mot or .csv file name"),
])
def test_bad_arguments_exit_2_with_a_message(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                             args: list[str], message: str) -> None:
    argv = [str(EXAMPLE), *args]
    if "--out" not in argv:
        argv += ["--out", str(tmp_path / "a.mot")]
    else:
        argv[argv.index("--out") + 1] = str(tmp_path / argv[argv.index("--out") + 1])
    assert main(argv) == 2
    assert message in capsys.readouterr().err


def test_missing_rest_pose_is_explained(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rec = load_recording(EXAMPLE)
    path = tmp_path / "norest.npz"
    np.savez(path, R=rec.R, t=rec.t, segments=np.array(rec.segments))
    assert main([str(path), "--table", "soma_gemx", "--out", str(tmp_path / "a.mot")]) == 2
    assert "rest: required key is missing" in capsys.readouterr().err


def test_module_entry_point_runs(tmp_path: Path) -> None:
    out = tmp_path / "m.mot"
    proc = subprocess.run([sys.executable, "-m", "core.extract", str(EXAMPLE), "--table", "soma_gemx",
                           "--out", str(out)], capture_output=True, text=True, check=False, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    assert out.exists() and "valid" in proc.stdout


def test_read_mot_errors_name_the_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.mot"
    bad.write_text("Coordinates\nendheader\ntime\ta\n0.0\t1.0\n0.1\n", encoding="utf-8")
    with pytest.raises(MotionFileError, match=r"bad\.mot: line 5: expected 2 values, got 1"):
        read_mot(bad)
    rad = tmp_path / "rad.mot"
    rad.write_text("x\ninDegrees=no\nendheader\ntime\ta\n0.0\t3.141592653589793\n", encoding="utf-8")
    assert read_mot(rad).column("a")[0] == pytest.approx(180.0)
