"""core/ is pure computation: no I/O, web or camera stack, no clock, no threads."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

import core

ROOT = Path(__file__).parents[2]
MODULES = sorted((ROOT / "core").rglob("*.py"))


def dotted(path: Path) -> str:
    """``core/io/motfile.py`` -> ``io.motfile`` (relative to core; a package's ``__init__`` is its name)."""
    parts = path.relative_to(ROOT / "core").with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts) or "__init__"


# loaded by nothing in core (scipy itself imports socket and threading, so those are checked
# statically below instead)
NOT_LOADED = ("asyncio", "sqlite3", "fastapi", "starlette", "uvicorn", "cv2", "mediapipe",
              "onnxruntime", "multiprocessing")
# never imported by core's own modules: no clock, sockets, threads, processes or databases
NOT_IMPORTED = {"asyncio", "socket", "threading", "multiprocessing", "subprocess", "sqlite3", "time",
                "datetime", "cv2", "fastapi", "starlette", "uvicorn", "requests", "urllib", "http"}
# the only modules that may touch files: the file formats, the calibration data and its inputs/outputs,
# and the command lines
FILE_MODULES = {"tables", "limits", "io.recording", "io.motfile", "extract", "calibration.trials",
                "calibration.synthetic_dataset", "calibration.fitting.document", "calibration.cli"}
# command lines may read a clock, to report how long a run took (never to compute angles)
CLI_MODULES = {"extract", "calibration.cli"}


def test_importing_core_loads_no_io_stack() -> None:
    code = ("import sys\n" + "".join(f"import core.{dotted(p)}\n" for p in MODULES if dotted(p) != "__init__")
            + f"print(','.join(m for m in {NOT_LOADED!r} if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.strip() == "", f"core loaded {out.stdout.strip()}"


def test_every_core_module_is_checked() -> None:
    """The checks below walk the subpackages too (a flat glob once missed them after a move)."""
    checked = {dotted(p) for p in MODULES}
    assert {"io.motfile", "analysis.summary", "calibration.cli", "rig.landmark_rig"} <= checked


@pytest.mark.parametrize("path", MODULES, ids=dotted)
def test_core_modules_import_no_clock_socket_or_thread(path: Path) -> None:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module.split(".")[0])
    forbidden = NOT_IMPORTED - {"time"} if dotted(path) in CLI_MODULES else NOT_IMPORTED
    assert not names & forbidden, f"{path.name} imports {sorted(names & forbidden)}"
    source = path.read_text(encoding="utf-8")
    if dotted(path) not in FILE_MODULES:
        for call in ("open(", ".read_text(", ".write_text(", "np.load(", "np.save"):
            assert call not in source, f"{path.name} touches files ({call})"


def test_public_names_are_exported() -> None:
    for name in core.__all__:
        assert hasattr(core, name), name
    for name in ("AngleExtractor", "extract_batch", "load_table", "FilterSpec", "swing_twist"):
        assert name in core.__all__
