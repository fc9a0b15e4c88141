"""Fixtures shared by the tests that run the app: a real SQLite store, and (tests/security) the app
under uvicorn replaying the squat example (tests with other needs define their own)."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from service.capture.supervisor import WorkerConfig
from service.server.app import create_app
from service.server.settings import Settings
from service.store import PostgresStore, SqliteStore
from tests.service.serving import instance, running, wait_ready
from tests.stores import backend, make_store, pg_run_database, pg_url  # noqa: F401  (fixtures)

SQUAT = Path(__file__).resolve().parents[1] / "examples" / "squat_soma.npz"


@pytest.fixture
def store(tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[SqliteStore]:
    """A real SQLite store in the test's own folder; with ``JOINTANGLES_TEST_STORE=postgres`` a
    PostgreSQL one instead (a fresh schema, tests/stores.py, also in ``JOINTANGLES_DATABASE`` for
    the command line), to run the app's tests on it."""
    if os.environ.get("JOINTANGLES_TEST_STORE", "").strip().lower() == "postgres":
        url = request.getfixturevalue("pg_url")
        request.getfixturevalue("monkeypatch").setenv("JOINTANGLES_DATABASE", url)  # `keys` finds it
        s: Any = PostgresStore(url, data_dir=tmp_path / "data")
    else:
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
