"""calibrations/soma_gemx.json against the paper's own rows, transcribed a second way.

``data/paper_appendix_rows.tex`` holds Tables A1, A2, A3 and B1 as cut verbatim from the
paper's LaTeX source; this test parses those rows and compares every number with the JSON
table, which was typed separately.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from core.tables import load_table

ROWS = (Path(__file__).parent / "data" / "paper_appendix_rows.tex").read_text(encoding="utf-8")
TABLE_PATH = Path(__file__).parents[2] / "calibrations" / "soma_gemx.json"
RAW = json.loads(TABLE_PATH.read_text(encoding="utf-8"))

# (paper joint, paper DOF or component index for the informational rows) -> channel name
A1_NAMES = {
    ("hip", "adduction"): "hip_adduction", ("hip", "flexion"): "hip_flexion",
    ("hip", "rotation"): "hip_rotation",
    ("shoulder", "adduction"): "arm_add", ("shoulder", "flexion"): "arm_flex",
    ("shoulder", "rotation"): "arm_rot",
    ("trunk", "adduction"): "lumbar_bending", ("trunk", "flexion"): "lumbar_extension",
    ("trunk", "rotation"): "lumbar_rotation",
    ("pelvis", "flexion"): "pelvis_tilt", ("pelvis", "adduction"): "pelvis_list",
    ("pelvis", "transverse (COM-yaw surrogate)"): "pelvis_rotation",
    ("knee", "flexion"): "knee_angle", ("knee", 1): "knee_c1", ("knee", 2): "knee_c2",
    ("elbow", "flexion"): "elbow_flex", ("elbow", 0): "elbow_c0", ("elbow", 1): "elbow_c1",
    ("ankle", "flexion"): "ankle_angle", ("ankle", "adduction"): "subtalar_angle",
    ("ankle", 0): "ankle_c0",
}
B1_NAMES = {
    "Ankle flex/ext": "ankle_angle", "Knee flex/ext": "knee_angle", "Hip flex/ext": "hip_flexion",
    "Hip add/abd": "hip_adduction", "Hip rotation": "hip_rotation", "Pelvis tilt": "pelvis_tilt",
    "Pelvis list": "pelvis_list", "Trunk flex/ext (lumbar proxy)": "lumbar_extension",
    "Trunk lateral bend (lumbar proxy)": "lumbar_bending",
    "Trunk rotation (lumbar proxy)": "lumbar_rotation", "Shoulder flex/ext": "arm_flex",
    "Shoulder abd/add": "arm_add", "Shoulder rotation": "arm_rot", "Elbow flex/ext": "elbow_flex",
    "Ankle inv/ev": "subtalar_angle",
}


def num(text: str) -> float:
    return float(text.strip().replace("−", "-").replace("+", ""))


def section(name: str) -> list[list[str]]:
    body = ROWS.split(f"% --- {name}\n")[1].split("% ---")[0]
    return [[c.strip() for c in line.removesuffix("\\\\").split("&")]
            for line in body.strip().splitlines()]


def channel(joint: str, name: str) -> dict:
    j = next(j for j in RAW["joints"] if j["name"] == joint)
    return next(c for c in j["channels"] if c["name"] == name)


def side_value(value: object, side: str | None) -> object:
    return value[side] if side is not None and isinstance(value, dict) else value


def test_table_a1_component_sign_offset_and_r() -> None:
    rows = section("Table A1")
    assert len(rows) == 36
    seen = set()
    for joint_side, dof, idx, sign, offset, r in rows:
        joint, _, side = joint_side.replace("\\_", "_").partition("_")
        side = side.lower() or None
        key = (joint, dof) if "off-axis" not in dof else (joint, int(idx))
        ch = channel(joint, A1_NAMES[key])
        seen.add((ch["name"], side))
        assert ch["component"] == int(idx), (joint_side, dof)
        assert side_value(ch["sign"], side) == int(sign), (joint_side, dof)
        assert ch["offset_deg"] == num(offset), (joint_side, dof)
        if r == "info":
            assert ch["role"] == "informational", (joint_side, dof)
        else:
            assert ch["role"] == "clinical" and side_value(ch["in_sample_r"], side) == num(r)
    assert len(seen) == 36


def test_table_a2_axes_as_printed() -> None:
    rows = section("Table A2")
    assert len(rows) == 7
    for label, *axes in rows:
        joint = label.split(" ")[0]
        j = next(j for j in RAW["joints"] if j["name"] == joint)
        for key, text in zip(("e1", "e2", "e3"), axes, strict=True):
            printed = [num(v) for v in text.strip("()").split(",")]
            assert j[key] == printed, (joint, key)


def test_table_a3_weights_and_offsets_as_printed() -> None:
    rows = section("Table A3")
    assert len(rows) == 15
    for label, dof, w1, w2, w3, delta in rows:
        joint = label.split(" ")[0]
        ch = channel(joint, A1_NAMES[(joint, dof)])
        assert ch["weights"] == [num(w1), num(w2), num(w3)], (joint, dof)
        assert ch["offset_deg"] == num(delta), (joint, dof)


def test_table_b1_heldout_metrics() -> None:
    rows = section("Table B1")
    per_channel = [r for r in rows if not r[0].startswith("\\textbf")]
    assert len(per_channel) == 25
    for label, mae, cmae, r in per_channel:
        words, side = (label[:-2], label[-1].lower()) if label[-2:] in (" R", " L") else (label, None)
        name = B1_NAMES[words]
        joint = next(j["name"] for j in RAW["joints"] if any(c["name"] == name for c in j["channels"]))
        held = side_value(channel(joint, name)["heldout"], side)
        r_value = float(re.findall(r"\d+\.\d+", r)[0])
        assert (held["mae_deg"], held["cmae_deg"], held["r"]) == (num(mae), num(cmae), r_value), label
        assert held.get("r_unreliable", False) == ("dagger" in r), label
    means = {r[0]: r for r in rows if r[0].startswith("\\textbf")}
    m15 = next(v for k, v in means.items() if "15-DOF" in k)
    metrics = RAW["provenance"]["metrics"]
    assert metrics["mae_15dof_deg"] == num(m15[1].split("{")[1].rstrip("}"))
    assert np.isclose(np.mean([num(r[1]) for r in per_channel[:15]]), metrics["mae_15dof_deg"], atol=0.01)


def test_loaded_table_exposes_the_paper_channels() -> None:
    table = load_table("soma_gemx")
    assert table.status == "published" and table.is_clinical
    chans = table.channels
    assert len(chans) == 36
    assert sum(c.clinical for c in chans) == 25
    by_name = {c.name: c for c in chans}
    for name in ("hip_flexion_r", "hip_adduction_l", "hip_rotation_r", "knee_angle_l",
                 "ankle_angle_r", "subtalar_angle_l", "lumbar_extension", "lumbar_bending",
                 "lumbar_rotation", "pelvis_tilt", "pelvis_list", "arm_flex_r", "arm_add_l",
                 "arm_rot_r", "elbow_flex_l"):
        assert by_name[name].clinical, name
    assert by_name["pelvis_rotation"].role == "informational"
    assert not by_name["pelvis_rotation"].clinical
    assert by_name["knee_c1_r"].role == "informational"
    assert by_name["hip_flexion_r"].label == "Hip flexion (right)"
    assert by_name["knee_angle_r"].heldout_mae_deg == 5.27
    # axes are normalised on load, never orthogonalised
    hip = next(j for j in table.joints if j.name == "hip")
    assert np.isclose(np.linalg.norm(hip.e1), 1.0, atol=1e-12)
    assert np.isclose(np.dot(hip.e1, hip.e3), 0.79, atol=0.01)


@pytest.mark.parametrize("joint", [j["name"] for j in RAW["joints"]])
def test_each_joint_names_soma_segments(joint: str) -> None:
    j = next(j for j in RAW["joints"] if j["name"] == joint)
    names = {v for k in ("parent", "child") for v in
             (j[k].values() if isinstance(j[k], dict) else [j[k]]) if v is not None}
    assert names <= {"Hips", "Chest", "LeftLeg", "RightLeg", "LeftShin", "RightShin", "LeftFoot",
                     "RightFoot", "LeftArm", "RightArm", "LeftForeArm", "RightForeArm"}
