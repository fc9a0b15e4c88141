"""README's commands that use shipped inputs, run as README writes them.

The commands are read from README.md itself (its ``sh`` blocks and the inline ``python -m
core.extract examples/...`` line), so a README edit that breaks one fails here. Each runs in a
shell from a scratch directory that links the checkout's ``.venv`` and ``examples`` (outputs land
there, not in the checkout); ``scripts/run`` changes to the checkout by itself. Servers get a
scratch data directory, a free port and their own shared-memory instance through ``JOINTANGLES_*``
variables, are waited for on ``/health``, then stopped with SIGTERM and must exit cleanly.
Commands with placeholder inputs (``walk.mp4``, ``manifest.csv``, a camera) are not run.
"""

from __future__ import annotations

import os
import re
import shlex
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from tests.service.serving import free_port

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text(encoding="utf-8")
pytestmark = pytest.mark.skipif(not (ROOT / ".venv" / "bin" / "python").exists(),
                                reason="README's commands use .venv/bin/python: run scripts/setup first")


def sh_commands() -> list[str]:
    """Every command line of README's ``sh`` blocks, without its trailing ``# comment``."""
    lines = []
    for block in re.findall(r"```sh\n(.*?)```", README, flags=re.S):
        for line in block.splitlines():
            command = re.split(r"\s+#\s", line, maxsplit=1)[0].strip()
            if command:
                lines.append(command)
    return lines


def readme_command(pattern: str) -> str:
    found = [c for c in sh_commands() if re.fullmatch(pattern, c)]
    assert len(found) == 1, f"README should have one command like {pattern!r}; its sh lines: {sh_commands()}"
    return found[0]


@pytest.fixture
def scratch(tmp_path: Path) -> Path:
    for name in (".venv", "examples"):
        (tmp_path / name).symlink_to(ROOT / name)
    return tmp_path


def run(command: str, cwd: Path, env: dict[str, str] | None = None, timeout: float = 120) -> str:
    done = subprocess.run(shlex.split(command), cwd=cwd, env={**os.environ, **(env or {})}, timeout=timeout,
                          capture_output=True, text=True)
    assert done.returncode == 0, f"{command!r} exited {done.returncode}:\n{done.stdout}\n{done.stderr}"
    return done.stdout


def test_the_inline_extract_command_writes_the_example_angles(scratch: Path) -> None:
    inline = re.findall(r"`(python -m core\.extract examples/[^`]+)`", README)
    assert inline, "README names `python -m core.extract examples/...`"
    for command in inline:
        run(command.replace("python ", ".venv/bin/python ", 1), scratch)
        out = scratch / command.split("--out ")[1].split()[0]
        lines = out.read_text(encoding="utf-8").splitlines()
        assert lines[0] == "Coordinates" and "knee_angle_r" in lines[lines.index("endheader") + 1]


def test_the_keys_command_creates_a_clinician_key(scratch: Path) -> None:
    command = readme_command(r"\.venv/bin/python -m service keys create .*")
    env = {"JOINTANGLES_DATA_DIR": str(scratch / "data")}
    created = run(command, scratch, env)
    assert "jak_" in created
    listed = run(".venv/bin/python -m service keys list", scratch, env)
    assert "clinician" in listed and "Dr A" in listed


@pytest.fixture
def server_env(tmp_path: Path) -> Iterator[dict[str, str]]:
    yield {"JOINTANGLES_DATA_DIR": str(tmp_path / "data"), "JOINTANGLES_PORT": str(free_port()),
           "JOINTANGLES_INSTANCE": f"readme{os.getpid()}"}


def serve_until_frames(command: str, cwd: Path, env: dict[str, str], timeout: float = 90
                       ) -> dict[str, object]:
    """Start a README ``scripts/...`` server command (the script path taken from the checkout), wait
    for its own stream's frames, stop it; its last ``/health``."""
    argv = shlex.split(command)
    proc = subprocess.Popen([str(ROOT / argv[0]), *argv[1:]], cwd=cwd, env={**os.environ, **env},
                            start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    health: dict[str, object] = {}
    try:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                health = httpx.get(f"http://127.0.0.1:{env['JOINTANGLES_PORT']}/health", timeout=2).json()
                streams = health.get("streams")
                live = isinstance(streams, dict) and streams.get("live", {}).get("frames", 0) > 0
                if live and health.get("status") == "ok":
                    break
            except httpx.TransportError:
                pass
            time.sleep(0.2)
        assert proc.poll() is None, f"{command!r} exited early:\n{proc.communicate()[0]}"
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        output = proc.communicate(timeout=30)[0]
    # uvicorn re-raises the signal it caught once it has shut down, so a clean stop reads -SIGTERM
    stopped = proc.returncode in (0, -signal.SIGTERM) and "Application shutdown complete" in output
    assert stopped, f"{command!r} did not stop cleanly ({proc.returncode}):\n{output}"
    assert health.get("status") == "ok", f"{command!r} never served frames; /health {health}:\n{output}"
    return health


def test_scripts_run_serves_the_replay_example(scratch: Path, server_env: dict[str, str]) -> None:
    command = readme_command(r"scripts/run --source replay:examples/\S+ .*")
    serve_until_frames(command, scratch, server_env)


def test_scripts_run_serves_its_built_in_default(scratch: Path, server_env: dict[str, str]) -> None:
    """No camera here: the built-in default falls back to the bundled clip through MediaPipe."""
    command = readme_command(r"scripts/run")
    health = serve_until_frames(command, scratch, server_env)
    assert health["worker"] is not None


def test_the_console_command_prints_angles(scratch: Path) -> None:
    command = readme_command(r"\.venv/bin/python -m service run")
    proc = subprocess.Popen(shlex.split(command), cwd=scratch, start_new_session=True, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    assert proc.stdout is not None
    lines: list[str] = []
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and len(lines) < 400:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            if re.search(r"knee_angle_r=-?\d+", line):
                break
    finally:
        os.killpg(proc.pid, signal.SIGINT)  # README: Ctrl-C stops
        rest = proc.communicate(timeout=30)[0]
    assert any(re.search(r"knee_angle_r=-?\d+", line) for line in lines), "".join(lines) + rest
    assert proc.returncode == 0, f"{command!r} did not stop cleanly on Ctrl-C ({proc.returncode}):\n{rest}"
