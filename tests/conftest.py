"""Fixtures shared by the tests that run the app: a real SQLite store, and (tests/security) the app
under uvicorn replaying the squat example (tests with other needs define their own)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from service.capture.supervisor import WorkerConfig
from service.server.app import create_app
from service.server.settings import Settings
from service.store import SqliteStore
from tests.service.serving import instance, running, wait_ready
from tests.stores import backend, make_store, pg_run_database, pg_url  # noqa: F401  (fixtures)

SQUAT = Path(__file__).resolve().parents[1] / "examples" / "squat_soma.npz"


@pytest.fixture
def store(tmp_path: Path) -> Iterator[SqliteStore]:
    """A real SQLite store in the test's own folder."""
    s = SqliteStore(tmp_path / "data")
    yield s
    s.close()


@pytest.fixture
def server(store: SqliteStore) -> Iterator[tuple[str, httpx.Client]]:
    """The app under a real uvicorn on loopback, keys on, replaying the squats at 2x: its address
    and an httpx client for it, once the service's own stream has frames."""
    source = WorkerConfig(source=f"replay:{SQUAT}", table="soma_gemx", replay_speed=2.0, loop=True)
    app = create_app(settings=Settings(instance=instance()), store=store, source=source)
    with running(app) as addr, httpx.Client(base_url=f"http://{addr}", timeout=30) as http:
        wait_ready(http)
        yield addr, http
