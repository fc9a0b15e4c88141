"""The store backends the tests run against: SQLite in the test's folder and PostgreSQL.

PostgreSQL's address comes from ``JOINTANGLES_TEST_DATABASE`` (default
``postgresql://127.0.0.1:5432/test``, used when it answers). Each test run creates a database
of its own on that server (``jointangles_test_<pid>_<hex>``) and drops it at the end; each
test gets a fresh schema in it (the store's URL selects it through ``search_path``), dropped
after the test. Where the server does not answer, PostgreSQL tests skip with how to start one;
under ``CI=true`` they fail instead.

Fixtures: ``backend`` ("sqlite", "postgres"; a test that takes it runs once per backend),
``make_store(**kwargs)`` (a store of the test's backend, closed after the test), ``pg_url``
(a fresh schema's URL) and ``pg_run_database`` (the run's database URL).
"""

from __future__ import annotations

import contextlib
import os
import secrets
import sqlite3
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any
from urllib.parse import quote

import psycopg
import pytest

from service.store import SqliteStore
from service.store.postgres import PostgresStore, describe_url

__all__ = ["BACKENDS", "backend", "database_down", "execute_raw", "make_store", "pg_run_database", "pg_url",
           "postgres_or_skip", "raw_errors", "throwaway_database", "url_with_schema"]

DEFAULT_TEST_DATABASE = "postgresql://127.0.0.1:5432/test"
BACKENDS = ("sqlite", "postgres")
HOW_TO_START = ("start PostgreSQL 15 on 127.0.0.1:5432 with a database 'test' (Debian: apt-get install "
                "postgresql, then sudo -u postgres createuser --superuser $USER && createdb test; or "
                "`docker compose -f deploy/compose.yaml up postgres`), or point JOINTANGLES_TEST_DATABASE "
                "at one (postgresql://USER@HOST:PORT/DB)")
#: What a raw statement the store's schema refuses raises, on either backend.
raw_errors = (sqlite3.DatabaseError, psycopg.Error)


def database_url_for_tests() -> str:
    return os.environ.get("JOINTANGLES_TEST_DATABASE", "").strip() or DEFAULT_TEST_DATABASE


def postgres_or_skip(url: str) -> None:
    """Skip (fail under CI=true) unless the server at ``url`` answers."""
    try:
        with psycopg.connect(url, connect_timeout=3, autocommit=True) as conn:
            conn.execute("SELECT 1")
    except psycopg.Error as exc:
        message = (f"PostgreSQL at {describe_url(url)} does not answer ({str(exc).strip()[:200]}): "
                   f"{HOW_TO_START}")
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(message, pytrace=False)
        pytest.skip(message)


def _with_dbname(url: str, dbname: str) -> str:
    params = psycopg.conninfo.conninfo_to_dict(url)
    params["dbname"] = dbname
    return psycopg.conninfo.make_conninfo("", **params)


def url_with_schema(url: str, schema: str) -> str:
    """``url`` (a URL or key=value conninfo) with ``search_path`` set to ``schema``, as a URL."""
    params = psycopg.conninfo.conninfo_to_dict(url)
    auth = ""
    if params.get("user"):
        auth = quote(str(params["user"]), safe="")
        if params.get("password"):
            auth += ":" + quote(str(params["password"]), safe="")
        auth += "@"
    host = params.get("host") or "127.0.0.1"
    port = params.get("port") or 5432
    return (f"postgresql://{auth}{host}:{port}/{quote(str(params.get('dbname') or ''), safe='')}"
            f"?options={quote(f'-csearch_path={schema}', safe='')}")


RUN_PREFIX = "jointangles_test_"


def _drop_leftovers(conn: psycopg.Connection[Any], url: str) -> None:
    """Drop the run databases of killed runs on this machine (a loopback server only: there the
    name's pid is a local process id, and a dead one's run will never drop its database)."""
    host = str(psycopg.conninfo.conninfo_to_dict(url).get("host") or "localhost")
    if (host not in ("127.0.0.1", "localhost", "::1") and not host.startswith("/")) \
            or not os.path.isdir("/proc/self"):  # no /proc (macOS): no way to tell a dead run
        return
    names = [r[0] for r in conn.execute("SELECT datname FROM pg_database WHERE datname LIKE %s",
                                        (RUN_PREFIX + "%",))]
    for name in names:
        pid = name[len(RUN_PREFIX):].split("_", 1)[0]
        if pid.isdigit() and not os.path.exists(f"/proc/{pid}"):
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


@pytest.fixture(scope="session")
def pg_run_database() -> Iterator[str]:
    """This run's own database (conninfo), dropped when the run ends."""
    admin = database_url_for_tests()
    postgres_or_skip(admin)
    name = f"{RUN_PREFIX}{os.getpid()}_{secrets.token_hex(4)}"
    with psycopg.connect(admin, autocommit=True) as conn:
        _drop_leftovers(conn, admin)
        conn.execute(f'CREATE DATABASE "{name}"')
    try:
        yield _with_dbname(admin, name)
    finally:
        with psycopg.connect(admin, autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


@pytest.fixture
def pg_url(pg_run_database: str) -> Iterator[str]:
    """A fresh, empty schema in the run's database: the URL a store of this test opens."""
    schema = f"t_{uuid.uuid4().hex[:16]}"
    with psycopg.connect(pg_run_database, autocommit=True) as conn:
        conn.execute(f"CREATE SCHEMA {schema}")
    try:
        yield url_with_schema(pg_run_database, schema)
    finally:
        with psycopg.connect(pg_run_database, autocommit=True) as conn:
            conn.execute(f"DROP SCHEMA IF EXISTS {schema} CASCADE")


@pytest.fixture(params=BACKENDS)
def backend(request: pytest.FixtureRequest) -> str:
    """The store backend of this run of the test ("sqlite" or "postgres")."""
    return str(request.param)


StoreFactory = Callable[..., Any]


@pytest.fixture
def make_store(backend: str, tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[StoreFactory]:
    """``make_store(**kwargs)``: a store of the test's backend on the test's own database (the
    same one on every call, like reopening a data directory); all are closed after the test.
    SQLite lives in ``tmp_path / "data"``; PostgreSQL keeps its subject key there."""
    url = request.getfixturevalue("pg_url") if backend == "postgres" else None
    made: list[Any] = []

    def make(**kwargs: Any) -> Any:
        data = kwargs.pop("data_dir", tmp_path / "data")
        store = SqliteStore(data, **kwargs) if url is None else PostgresStore(url, data_dir=data, **kwargs)
        made.append(store)
        return store

    yield make
    for store in made:
        store.close()


def execute_raw(store: Any, statement: str) -> list[tuple[Any, ...]]:
    """Run one SQL statement on the store's database outside the store (its own connection,
    committed), as an operator or an attacker with database access would; the rows it returns."""
    if isinstance(store, SqliteStore):
        conn = sqlite3.connect(store.path, isolation_level=None)
        try:
            return [tuple(r) for r in conn.execute(statement).fetchall()]
        finally:
            conn.close()
    with psycopg.connect(store.conninfo, autocommit=True) as pg:
        cur = pg.execute(statement)
        return [tuple(r) for r in cur.fetchall()] if cur.description else []


@contextlib.contextmanager
def throwaway_database(admin_url: str) -> Iterator[tuple[str, str]]:
    """A database of its own on the server of ``admin_url`` (for a test that takes it away):
    its name and URL; dropped afterwards."""
    name = f"jt_down_{uuid.uuid4().hex[:8]}"
    with psycopg.connect(admin_url, autocommit=True) as admin:
        admin.execute(f'CREATE DATABASE "{name}"')
    try:
        yield name, url_with_schema(psycopg.conninfo.make_conninfo(admin_url, dbname=name), "public")
    finally:
        with psycopg.connect(admin_url, autocommit=True) as admin:
            admin.execute(f'ALTER DATABASE "{name}" WITH ALLOW_CONNECTIONS true')
            admin.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


@contextlib.contextmanager
def database_down(admin_url: str, name: str) -> Iterator[None]:
    """The database refuses new connections and its sessions are cut, as in a restart of the
    server, until the block ends."""
    with psycopg.connect(admin_url, autocommit=True) as admin:
        admin.execute(f'ALTER DATABASE "{name}" WITH ALLOW_CONNECTIONS false')
        admin.execute("SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = %s", (name,))
    try:
        yield
    finally:
        with psycopg.connect(admin_url, autocommit=True) as admin:
            admin.execute(f'ALTER DATABASE "{name}" WITH ALLOW_CONNECTIONS true')
