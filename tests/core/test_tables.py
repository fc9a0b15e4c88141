"""Loading and validating skeleton and calibration-table files: every error names its field."""

from __future__ import annotations

import copy
import itertools
import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from core.schema import UNIT_ULPS, Field
from core.tables import (
    SchemaError,
    load_skeleton,
    load_table,
    parse_skeleton,
    parse_table,
    shipped_tables,
    skeleton_for,
)

ROOT = Path(__file__).parents[2]
SOMA = json.loads((ROOT / "calibrations" / "soma_gemx.json").read_text(encoding="utf-8"))
SKELETON = json.loads((ROOT / "calibrations" / "skeletons" / "soma.json").read_text(encoding="utf-8"))


def table_with(edit: Any) -> dict[str, Any]:
    doc = copy.deepcopy(SOMA)
    edit(doc)
    return doc


def joint(doc: dict[str, Any], name: str) -> dict[str, Any]:
    return next(j for j in doc["joints"] if j["name"] == name)


def set_(obj: dict[str, Any], key: str, value: Any) -> None:
    obj[key] = value


BAD_TABLES = [
    (lambda d: set_(joint(d, "hip"), "e1", [0.8, 0.0, 0.0]),
     r"joints\[1\] \(hip\)\.e1: expected a unit vector \(\|e\| = 1 ± 0\.002\), got \|e\| = 0\.8000"),
    (lambda d: set_(joint(d, "hip"), "e2", [0.0, 1.0]),
     r"joints\[1\] \(hip\)\.e2: expected a list of 3 finite numbers, got 2"),
    (lambda d: set_(joint(d, "knee")["child"], "r", "RightCalf"),
     r"joints\[2\] \(knee\)\.child\.r: segment 'RightCalf' is not in the SOMA skeleton"),
    (lambda d: set_(joint(d, "hip")["channels"][0], "weights", [1.0, 0.0]),
     r"channels\[0\] \(hip_flexion\)\.weights: expected a list of 3 finite numbers, got 2"),
    (lambda d: set_(joint(d, "hip")["channels"][0], "weights", [1.0, "x", 0.0]),
     r"weights\[1\]: expected a finite number, got 'x'"),
    (lambda d: set_(d, "body_model", "SMPL"), r"body_model: unknown body model 'SMPL'"),
    (lambda d: set_(d, "status", "approved"), r"status: expected one of \['published'"),
    (lambda d: set_(joint(d, "hip")["channels"][0], "offest_deg", 1.0),
     r"\(hip_flexion\): unknown field\(s\) \['offest_deg'\]"),
    (lambda d: set_(joint(d, "hip")["channels"][0], "sign", {"r": 2, "l": -1}),
     r"\(hip_flexion\)\.sign\.r: expected \+1 or -1, got 2"),
    (lambda d: set_(joint(d, "hip")["channels"][0], "sign", {"r": 1}),
     r"\(hip_flexion\)\.sign\.l: required field is missing"),
    (lambda d: joint(d, "hip")["channels"][0].pop("regime"),
     r"\(hip_flexion\)\.regime: a clinical channel must state its accuracy regime"),
    (lambda d: set_(joint(d, "knee")["channels"][1], "name", "knee_angle"),
     r"duplicate channel name\(s\) \['knee_angle_l', 'knee_angle_r'\]"),
    (lambda d: set_(joint(d, "hip")["channels"][0], "source", "travel_yaw"),
     r"\(hip_flexion\)\.source: source 'travel_yaw' is only defined for the root"),
    (lambda d: set_(joint(d, "trunk"), "sign", 1), r"joints\[4\] \(trunk\): unknown field\(s\) \['sign'\]"),
    (lambda d: set_(joint(d, "trunk")["channels"][0], "sign", {"r": 1, "l": 1}),
     r"\(lumbar_extension\)\.sign: a central joint takes one value, not one per side"),
    (lambda d: set_(d, "format_version", 2), r"format_version: expected one of \[1\], got 2"),
    (lambda d: set_(d, "format", "table"), r"format: expected 'clinical-angle-table', got 'table'"),
    (lambda d: d.pop("provenance"), r"provenance: required field is missing"),
    (lambda d: set_(joint(d, "hip"), "sides", ["r"]), r"\(hip\)\.sides: expected \[\"r\", \"l\"\] or null"),
    (lambda d: set_(joint(d, "hip")["channels"][0], "weights", [0, 0, 0]),
     r"\(hip_flexion\)\.weights: expected at least one non-zero weight"),
    (lambda d: set_(joint(d, "hip"), "parent", None),
     r"\(hip\)\.sides: the root joint \(parent null\) is central: it has no sides"),
    (lambda d: set_(joint(d, "trunk"), "parent", None),
     r"at most one root joint \(parent null\) is allowed, got \['pelvis', 'trunk'\]"),
    (lambda d: set_(joint(d, "pelvis")["channels"][0], "role", "diagnostic"),
     r"\(pelvis_tilt\)\.role: expected one of \['clinical', 'informational'\]"),
]


@pytest.mark.parametrize(("edit", "message"), BAD_TABLES)
def test_bad_table_names_the_field(edit: Any, message: str) -> None:
    with pytest.raises(SchemaError, match=message) as info:
        parse_table(table_with(edit), doc="soma_gemx.json")
    assert str(info.value).startswith("soma_gemx.json: ")


def test_the_shipped_table_parses() -> None:
    assert "soma_gemx" in shipped_tables()
    table = parse_table(copy.deepcopy(SOMA), doc="soma_gemx.json")
    assert table.id == "soma_gemx" and table.skeleton.body_model == "SOMA"


def without_heldout(doc: dict[str, Any]) -> None:
    for j in doc["joints"]:
        for ch in j["channels"]:
            ch.pop("heldout", None)


def test_status_decides_what_may_be_called_clinical() -> None:
    # 'validated' without the paper's held-out numbers: most of them fail the validation
    # thresholds, which a validated table must pass (tests/core/test_validation_thresholds.py)
    for status, clinical in (("published", True), ("validated", True), ("geometric", False),
                             ("uncalibrated", False)):
        table = parse_table(table_with(lambda d, s=status: (set_(d, "status", s), without_heldout(d))),
                            doc="t")
        assert table.is_clinical is clinical
        assert any(c.clinical for c in table.channels) is clinical


def test_load_table_by_name_and_path_and_bad_files(tmp_path: Path) -> None:
    assert load_table("soma_gemx").id == load_table(ROOT / "calibrations" / "soma_gemx.json").id
    with pytest.raises(SchemaError, match=r"no table 'nope': shipped are \[.*'soma_gemx'"):
        load_table("nope")
    with pytest.raises(SchemaError, match=r"missing\.json: no such file"):
        load_table(tmp_path / "missing.json")
    broken = tmp_path / "broken.json"
    broken.write_text('{"format": ', encoding="utf-8")
    with pytest.raises(SchemaError, match=r"broken\.json: not valid JSON"):
        load_table(broken)


def test_a_table_file_is_parsed_once_per_content_of_it(tmp_path: Path) -> None:
    """Every live stream loads its table: the parsed table is shared until the file's bytes
    change, even a rewrite of the same size with the same modification time; a file that fails
    is not kept, so it fails every time."""
    path = tmp_path / "t.json"
    first_doc, second_doc = copy.deepcopy(SOMA), copy.deepcopy(SOMA)
    first_doc["title"], second_doc["title"] = "version aaaa", "version bbbb"
    path.write_text(json.dumps(first_doc), encoding="utf-8")
    stamp = path.stat()
    first = load_table(path)
    assert load_table(path) is first and load_table("soma_gemx") is load_table("soma_gemx")
    path.write_text(json.dumps(second_doc), encoding="utf-8")
    os.utime(path, ns=(stamp.st_atime_ns, stamp.st_mtime_ns))  # same size, same time: new bytes
    assert path.stat().st_size == stamp.st_size
    again = load_table(path)
    assert again is not first and (first.title, again.title) == ("version aaaa", "version bbbb")
    path.write_text('{"format": ', encoding="utf-8")
    for _ in range(2):
        with pytest.raises(SchemaError, match=r"t\.json: not valid JSON"):
            load_table(path)


def test_skeleton_files(tmp_path: Path) -> None:
    skel = skeleton_for("SOMA")
    assert skel.roles["upper_leg_l"] == "LeftLeg" and skel.rest_pose == "from_stream"
    doc = copy.deepcopy(SKELETON)
    doc["roles"]["foot_l"] = "LeftShin"
    with pytest.raises(SchemaError, match=r"roles: segment name\(s\) \['LeftShin'\] given to more than"):
        parse_skeleton(doc, doc="soma.json")
    doc = copy.deepcopy(SKELETON)
    del doc["roles"]["chest"]
    with pytest.raises(SchemaError, match=r"soma\.json: roles\.chest: required field is missing"):
        parse_skeleton(doc, doc="soma.json")
    doc = copy.deepcopy(SKELETON)
    doc["up"] = [0, 2, 0]
    path = tmp_path / "s.json"
    path.write_text(json.dumps(doc), encoding="utf-8")
    with pytest.raises(SchemaError, match=r"s\.json: up: expected a unit vector"):
        load_skeleton(path)


# -- unit vectors: normalising is idempotent and stable to the last digit ---------------------


def unit_of(values: Any) -> tuple[float, float, float]:
    """``values`` read as a unit vector, as the table and skeleton loaders read ``e1`` or ``up``."""
    out: tuple[float, float, float] = Field({"e": [float(v) for v in values]}, "t", "t.json").unit_vector("e")
    return out


def random_vectors(n: int, seed: int) -> np.ndarray:
    """``[n, 3]`` random directions with norms within the loaders' tolerance (1 ± 0.002)."""
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(n, 3))
    out: np.ndarray = v / np.linalg.norm(v, axis=1, keepdims=True) * rng.uniform(0.999, 1.001, (n, 1))
    return out


def test_normalising_a_normalised_vector_changes_nothing() -> None:
    for v in random_vectors(2000, seed=0):
        u = unit_of(v)
        # the property is that nothing changes: exact equality is the point of the test
        assert unit_of(u) == u, f"{v.tolist()} -> {u} -> {unit_of(u)}"
        assert math.hypot(*u) == pytest.approx(1.0, abs=UNIT_ULPS)
        assert u == pytest.approx(tuple(v / np.linalg.norm(v)), abs=1e-15)


def test_a_one_ulp_change_moves_a_unit_vector_by_at_most_a_few_ulp() -> None:
    for v in random_vectors(300, seed=1):
        u = np.array(unit_of(v))
        for k, direction in itertools.product(range(3), (-np.inf, np.inf)):
            bumped = u.copy()
            bumped[k] = np.nextafter(u[k], direction)
            w = np.array(unit_of(bumped))
            assert np.allclose(w, u, rtol=0.0, atol=4 * UNIT_ULPS)
            assert unit_of(w) == tuple(w)  # still a fixed point of normalisation
            away = v.copy()  # and a one-ulp change of a not yet unit input
            away[k] = np.nextafter(v[k], direction)
            assert np.allclose(unit_of(away), u, rtol=0.0, atol=4 * UNIT_ULPS)


def test_a_skeleton_written_and_read_again_is_unchanged() -> None:
    doc = copy.deepcopy(SKELETON)
    for seed, v in enumerate(random_vectors(50, seed=2)):
        doc["pelvis_forward"] = v.tolist()
        skel = parse_skeleton(doc, doc=f"soma {seed}")
        again = parse_skeleton({**doc, "pelvis_forward": list(skel.pelvis_forward)}, doc="written")
        assert again == skel
