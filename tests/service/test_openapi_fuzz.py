"""schemathesis against the running service's own OpenAPI schema: no request gets a 500."""

from __future__ import annotations

import itertools
import os
import shutil
import subprocess
import sys
from pathlib import Path

from service.capture.worker import WorkerConfig
from service.server.app import create_app
from service.server.settings import Settings
from service.store import Role, SqliteStore
from tests.service.serving import running

ROOT = Path(__file__).resolve().parents[2]
SQUAT = ROOT / "examples" / "squat_soma.npz"
_count = itertools.count()


def test_no_generated_request_causes_a_server_error(tmp_path: Path) -> None:
    store = SqliteStore(tmp_path / "data")
    admin = store.create_api_key(name="fuzz", role=Role.ADMIN)[1]
    source = WorkerConfig(source=f"replay:{SQUAT}", table="soma_gemx", loop=True)
    app = create_app(settings=Settings(instance=f"f{os.getpid()}-{next(_count)}"), store=store, source=source)
    exe = shutil.which("schemathesis", path=str(Path(sys.executable).parent)) or "schemathesis"
    try:
        with running(app) as addr:
            run = subprocess.run(
                [exe, "run", f"http://{addr}/openapi.json", "--checks", "not_a_server_error",
                 "--max-examples", "8", "--seed", "1", "-H", f"Authorization: Bearer {admin}",
                 "--no-color"], capture_output=True, text=True, timeout=600, cwd=tmp_path)
    finally:
        store.close()
    assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-2000:]
    assert "passed" in run.stdout
