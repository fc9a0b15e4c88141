"""Joint limits (calibrations/joint_limits.json): the shipped file, its API and its validation."""

from __future__ import annotations

import copy
import json
import re
from pathlib import Path
from typing import Any

import pytest

from core.limits import JOINT_LIMITS_FILE, load_joint_limits, parse_joint_limits
from core.schema import SchemaError
from core.tables import load_table, shipped_tables

DOC = json.loads(JOINT_LIMITS_FILE.read_text(encoding="utf-8"))


def test_the_shipped_limits_cover_every_opensim_channel_of_the_shipped_tables() -> None:
    limits = load_joint_limits()
    assert limits is load_joint_limits(), "parsed once"
    assert "joint_limits" not in shipped_tables(), "not a calibration table"
    diagnostics = re.compile(r"_c[012](_[rl])?$|^foot_rotation_[rl]$")  # the tables' own components
    for name in shipped_tables():
        for ch in load_table(name).channels:
            assert ch.name in limits or diagnostics.search(ch.name), (name, ch.name)
    for ch in limits.channels:
        lo, hi = limits.range(ch)
        assert -180.0 <= lo < 0.0 < hi <= 180.0, ch  # neutral (0) is always plausible
    assert limits.range("knee_angle_r") == limits.range("knee_angle_l")
    lo, hi = limits.range("knee_angle_r")
    assert lo <= 0.0 and hi >= 140.0, "at least the OpenSim model's knee range"


def test_lookups_name_what_is_missing() -> None:
    limits = load_joint_limits()
    with pytest.raises(KeyError, match=r"no range for channel 'knee_c1_r'; they have \['ankle_angle_l'"):
        limits.range("knee_c1_r")
    assert limits.get("knee_c1_r") is None and limits.get("knee_c1_r", (-1.0, 1.0)) == (-1.0, 1.0)


def edited(path: list[str], value: Any) -> Any:
    doc = copy.deepcopy(DOC)
    node = doc
    for key in path[:-1]:
        node = node[key]
    if value is None:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return doc


@pytest.mark.parametrize(("path", "value", "message"), [
    (["format"], "clinical-angle-table", r"format: expected 'joint-limits'"),
    (["format_version"], 2, r"format_version: expected one of \[1\], got 2"),
    (["channels", "knee_angle_r", "range"], [10, 5], r"channels.knee_angle_r.range: expected min < max"),
    (["channels", "knee_angle_r", "range"], [-30, 200], r"range: expected a range within \[-180"),
    (["channels", "knee_angle_r", "range"], [-30], r"range: expected a list of 2 finite numbers"),
    (["channels", "knee_angle_r", "basis"], None, r"knee_angle_r.basis: required field is missing"),
    (["channels", "knee_angle_r", "rnage"], [0, 1], r"knee_angle_r: unknown field\(s\) \['rnage'\]"),
    (["channels", "Knee Angle"], {"range": [0, 1], "basis": "x"}, r"expected a channel name in lower case"),
    (["channels"], {}, r"channels: expected at least one channel"),
    (["provenance", "source"], None, r"provenance.source: required field is missing"),
])
def test_a_bad_file_is_refused_naming_the_field(path: list[str], value: Any, message: str) -> None:
    with pytest.raises(SchemaError, match=r"^limits.json: .*" + message):
        parse_joint_limits(edited(path, value), doc="limits.json")


def test_a_file_elsewhere_loads_and_a_missing_one_is_named(tmp_path: Path) -> None:
    p = tmp_path / "mine.json"
    p.write_text(json.dumps(edited(["channels", "knee_angle_r", "range"], [-10, 150])), encoding="utf-8")
    assert load_joint_limits(p).range("knee_angle_r") == (-10.0, 150.0)
    with pytest.raises(SchemaError, match=r"nope.json: no such file"):
        load_joint_limits(tmp_path / "nope.json")
