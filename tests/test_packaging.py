"""The built wheel holds what the service reads at run time, and an install of it serves the pages.

The wheel is built from a copy of what the Dockerfile copies (pyproject.toml, README.md, core/,
calibrations/, service/; caches left out), offline: ``pip wheel --no-deps --no-build-isolation
--no-index`` with the environment's setuptools. The browser libraries are checked only where
``scripts/setup`` installed them (always under ``CI=true``).
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
import zipfile
from pathlib import Path

import pytest

from service.assets import DEMO_CLIP
from service.server.pages import VENDORED, WEB, vendor_missing

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ("pyproject.toml", "README.md", "core", "calibrations", "service")
CACHES = shutil.ignore_patterns("__pycache__", "*.py[cod]", ".mypy_cache", ".ruff_cache", ".pytest_cache")


def _rel(path: Path) -> str:
    return path.relative_to(ROOT).as_posix()


def _files(folder: Path, pattern: str = "*") -> list[Path]:
    return sorted(p for p in folder.rglob(pattern) if p.is_file() and "__pycache__" not in p.parts)


def _names(wheel: Path) -> set[str]:
    with zipfile.ZipFile(wheel) as z:
        return set(z.namelist())


def _vendor_files() -> dict[str, list[Path]]:
    """URL name -> the files of the folder pages.py serves under /vendor/<name>/."""
    out = {}
    for name, (package, sub, _) in VENDORED.items():
        out[name] = _files(WEB / "node_modules" / package / sub)
    return out


def _vendor_installed() -> bool:
    if os.environ.get("CI") == "true":
        assert vendor_missing() == [], "under CI=true scripts/setup installs the browser libraries"
    return not vendor_missing()


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    src = tmp_path_factory.mktemp("src")
    for name in SHIPPED:
        if (ROOT / name).is_dir():
            shutil.copytree(ROOT / name, src / name, ignore=CACHES)
        else:
            shutil.copy2(ROOT / name, src / name)
    out = tmp_path_factory.mktemp("dist")
    build = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index",
         "--no-cache-dir", "-q", str(src), "-w", str(out)],
        capture_output=True, text=True, timeout=240, cwd=src)
    assert build.returncode == 0, f"pip wheel failed:\n{build.stdout}\n{build.stderr}"
    wheels = list(out.glob("jointangles-*.whl"))
    assert len(wheels) == 1, f"expected one jointangles wheel in {out}, found {wheels}"
    return wheels[0]


def test_wheel_holds_the_code_and_the_data_the_service_reads(wheel: Path) -> None:
    names = _names(wheel)
    expected = {
        "modules": [p for d in ("core", "service", "calibrations") for p in _files(ROOT / d, "*.py")],
        "pages": _files(WEB / "pages", "*.html"),
        "static": _files(WEB / "static"),
        "calibrations": _files(ROOT / "calibrations", "*.json"),
        "migrations": _files(ROOT / "service" / "store" / "migrations", "*.sql"),
        "demo clip": [DEMO_CLIP],
    }
    for what, paths in expected.items():
        assert paths, f"no {what} found in the checkout: the test looks in the wrong place"
        missing = [_rel(p) for p in paths if _rel(p) not in names]
        assert not missing, f"{what} missing from {wheel.name}: {missing}"
    assert not [n for n in names if n.startswith(("tests/", "bench/", "examples/"))], "only the packages ship"
    assert not [n for n in names if "__pycache__" in n or n.endswith(".pyc")]


def test_wheel_holds_the_vendored_browser_libraries(wheel: Path) -> None:
    if not _vendor_installed():
        pytest.skip(f"browser libraries not installed ({vendor_missing()}); scripts/setup installs them")
    names = _names(wheel)
    for name, paths in _vendor_files().items():
        assert paths, f"/vendor/{name}: its folder is empty"
        missing = [_rel(p) for p in paths if _rel(p) not in names]
        assert not missing, f"/vendor/{name}: files pages.py serves are missing from the wheel: {missing}"
    others = [n for n in names if "/node_modules/" in n and not any(
        n == _rel(p) for paths in _vendor_files().values() for p in paths)]
    allowed = {"LICENSE", "README.md", "package.json"}  # each package's licence and version
    assert all(n.rsplit("/", 1)[-1] in allowed for n in others), \
        f"node_modules files beyond the served folders: {sorted(others)[:10]}"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# Run with cwd outside the checkout and PYTHONPATH=<install dir>: it proves the installed copy is
# the one imported, then runs `python -m service serve ...` from it.
_SERVE = """
import runpy, sys
from pathlib import Path
import service
where = Path(service.__file__).resolve()
if not where.is_relative_to(Path(sys.argv[1]).resolve()):
    sys.exit(f"imported {where}, not the installed copy under {sys.argv[1]}")
sys.argv = ["service", *sys.argv[2:]]
runpy.run_module("service", run_name="__main__", alter_sys=True)
"""


def _get(url: str) -> tuple[int, bytes]:
    try:
        with urllib.request.urlopen(url, timeout=10) as answer:
            return answer.status, answer.read()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read()


def test_an_installed_wheel_serves_the_pages_and_the_browser_libraries(wheel: Path, tmp_path: Path) -> None:
    target, work = tmp_path / "site", tmp_path / "work"
    work.mkdir()
    install = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-index",
                              "--no-compile", "-q", "--target", str(target), str(wheel)],
                             capture_output=True, text=True, timeout=120)
    assert install.returncode == 0, f"pip install --target failed:\n{install.stderr}"
    port = _free_port()
    env = dict(os.environ, PYTHONPATH=str(target), PYTHONDONTWRITEBYTECODE="1")
    args = ["serve", "--source", f"replay:{ROOT / 'examples' / 'squat_soma.npz'}", "--table", "soma_gemx",
            "--no-auth", "--port", str(port), "--data-dir", str(work / "data"),
            "--instance", f"pkg{port}", "--log-level", "warning"]
    log = work / "server.log"
    with open(log, "w") as out:
        server = subprocess.Popen([sys.executable, "-c", _SERVE, str(target), *args], cwd=work, env=env,
                                  stdout=out, stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            if server.poll() is not None:
                pytest.fail(f"the installed service exited with {server.returncode}:\n{log.read_text()}")
            try:
                if _get(f"{base}/health")[0] == 200:
                    break
            except OSError:
                pass
            assert time.monotonic() < deadline, f"no answer in 60 s:\n{log.read_text()}"
            time.sleep(0.2)
        for path in ("/live", "/kiosk", "/sessions", "/static/js/live.js"):
            status, body = _get(base + path)
            assert status == 200 and body, f"GET {path} -> {status}"
        if _vendor_installed():
            for name, paths in _vendor_files().items():
                package, sub, _ = VENDORED[name]
                first = paths[0]
                url = f"/vendor/{name}/{first.relative_to(WEB / 'node_modules' / package / sub).as_posix()}"
                status, body = _get(base + url)
                assert status == 200, f"GET {url} -> {status}"
                assert body == first.read_bytes(), f"GET {url}: not the file the checkout holds"
    finally:
        server.terminate()
        try:
            server.wait(20)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait(5)


@pytest.mark.parametrize("flag", ["--cutoff-hz", "--cutoff"])
def test_every_command_takes_the_cutoff_under_one_name_and_its_alias(flag: str) -> None:
    """README names ``--cutoff-hz`` (the unit in the name, as the setting ``cutoff_hz``);
    ``--cutoff`` stays as an alias in serve, process and core.extract alike."""
    from core.extract import parser as extract_parser
    from service.__main__ import parser as service_parser
    from service.server.settings import settings_from

    extract = extract_parser().parse_args(["rec.npz", "--out", "x.mot", flag, "4.5"])
    process = service_parser().parse_args(["process", "clip.mp4", "--out", "x.mot", flag, "4.5"])
    serve = service_parser().parse_args(["serve", flag, "4.5"])
    assert extract.cutoff == pytest.approx(4.5) and process.cutoff == pytest.approx(4.5)
    assert settings_from(serve, env={}).cutoff_hz == pytest.approx(4.5)
