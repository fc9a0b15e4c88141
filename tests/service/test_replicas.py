"""API replicas: ``--source none`` (no camera, no worker), and replicas that share live streams and
tickets through Redis (service/server/bus/), each a real uvicorn on loopback."""

from __future__ import annotations

from pathlib import Path

import httpx
import pytest
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from service.__main__ import main
from service.capture.supervisor import WorkerConfig
from service.server.app import create_app
from service.server.settings import Settings
from service.source_spec import NO_SOURCE, source_kind
from service.store import SqliteStore
from tests.service.serving import instance, running


def test_source_none_is_an_api_replica_without_a_worker(tmp_path: Path) -> None:
    store = SqliteStore(tmp_path / "data")
    try:
        app = create_app(settings=Settings(instance=instance(), no_auth=True, source=NO_SOURCE), store=store,
                         source=WorkerConfig(source=NO_SOURCE))
        with running(app) as addr, httpx.Client(base_url=f"http://{addr}", timeout=30) as http:
            health = http.get("/health").json()
            assert health["status"] == "ok" and health["worker"] is None and health["streams"] == {}
            assert http.get("/api/streams").json() == []
            assert app.state.runtime.supervisor is None
            with pytest.raises(InvalidStatus) as refused:  # closed before accept: no stream here
                connect(f"ws://{addr}/ws/live").close()
            assert refused.value.response.status_code == 403
    finally:
        store.close()


def test_source_none_on_the_command_line(capsys: pytest.CaptureFixture[str]) -> None:
    assert source_kind("none") == "none"
    assert main(["--check-config", "--source", "none"]) == 0
    assert "source = none" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["run", "--source", "none"])
    assert "API-only replica" in capsys.readouterr().err
