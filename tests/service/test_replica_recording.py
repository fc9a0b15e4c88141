"""Recording across replicas (issue 15): leases renewed on a timer, the sweep that interrupts a dead
replica's recordings, commands that reach the replica holding a stream, and an invite's session
resumed on any replica. Real uvicorn replicas on loopback; the replicas' tests share the machine's
PostgreSQL (127.0.0.1:5432) and Redis (127.0.0.1:6379), skipping with how to start them when they
do not answer (failing under ``CI=true``)."""

from __future__ import annotations

import json
import os
import signal
import time
from collections.abc import Iterator
from contextlib import ExitStack, closing, contextmanager
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import redis
from fastapi import FastAPI
from websockets.sync.client import ClientConnection, connect

import service.store.postgres
import service.store.sqlite
from service.capture.supervisor import WorkerConfig
from service.server.app import create_app
from service.server.sessions import recording
from service.server.settings import Settings
from service.source_spec import NO_SOURCE
from service.store import InviteScope, SessionState, SqliteStore
from service.store.base import RECORDING_LEASE_S
from service.store.postgres import PostgresStore
from tests.redis_fixtures import throwaway_redis
from tests.service.ingest_clients import REC, closed_with, landmark_frame, rot_frame, soma_hello
from tests.service.serving import CONSENT, free_port, instance, replica_process, running, wait_for
from tests.service.stick_figures import stick_figure

NO_WORKER = WorkerConfig(source=NO_SOURCE)


@pytest.fixture
def short_lease(monkeypatch: pytest.MonkeyPatch) -> float:
    """Leases of 2 s renewed every 0.5 s, so that a test sees several renewals and an expiry."""
    lease = 2.0
    for module in (service.store.sqlite, service.store.postgres):
        monkeypatch.setattr(module, "RECORDING_LEASE_S", lease)
    monkeypatch.setattr(recording, "LEASE_RENEW_S", lease / 4)
    return lease


@contextmanager
def ingest(addr: str, stream: str, frames: int = 10) -> Iterator[ClientConnection]:
    """A patient's ingest connection on ``stream`` that sent its first ``frames`` frames."""
    with connect(f"ws://{addr}/ws/ingest", max_queue=None) as ws:
        ws.send(json.dumps(soma_hello(stream=stream)))
        assert json.loads(ws.recv(timeout=30))["type"] == "ready"
        for k in range(frames):
            ws.send(rot_frame(k))
        yield ws


def create(http: httpx.Client, stream: str) -> dict[str, Any]:
    made = http.post("/api/sessions", json={"subject": "P15", "exercise": "squat", "consent": CONSENT,
                                            "stream": stream})
    assert made.status_code == 201, made.text
    return dict(made.json())


def started_when_ready(http: httpx.Client, sid: str) -> dict[str, Any]:
    """Start ``sid`` once its stream has frames (409 until then)."""
    answer: list[httpx.Response] = []

    def start() -> bool:
        answer[:] = [http.post(f"/api/sessions/{sid}/start")]
        return answer[0].status_code != 409 or "no frames yet" not in answer[0].text
    wait_for(start, 30, f"session {sid} to start", poll_s=0.2)
    assert answer[0].status_code == 200, answer[0].text
    return dict(answer[0].json())


def test_a_recording_without_frames_keeps_its_lease_and_a_dead_replicas_recording_is_interrupted(
        tmp_path: Path, short_lease: float) -> None:
    """A paused patient sends nothing: the lease is renewed on the timer, not by batches. A session
    whose holder renews nothing (a replica that was killed) is interrupted by the sweep, with the
    reason and an audit entry, soon after its lease runs out."""
    assert RECORDING_LEASE_S <= 15  # issue 15: a killed replica's recordings end within seconds
    with closing(SqliteStore(tmp_path / "data")) as store:
        app = create_app(settings=Settings(instance=instance(), no_auth=True, source=NO_SOURCE), store=store,
                         source=NO_WORKER)
        with running(app) as addr, httpx.Client(base_url=f"http://{addr}", timeout=30) as http, \
                ingest(addr, "paused-1"):
            sid = create(http, "paused-1")["id"]
            assert started_when_ready(http, sid)["state"] == "recording"
            me = store.get_session(sid).lease_holder
            assert me == recording.holder(app.state.runtime) == app.state.runtime.settings.instance
            ghost = store.create_session(subject="P16", consent={"given": True}, provenance={}).id
            info = store.get_session(sid).stream
            assert info is not None
            store.start_session(ghost, stream=info, channels=store.get_session(sid).channels, holder="ghost")
            started = time.time()
            wait_for(lambda: store.get_session(ghost).state is SessionState.INTERRUPTED, short_lease + 15,
                     "the sweep to interrupt the ghost replica's recording")
            assert time.time() - started >= short_lease - 0.5  # not before its lease ran out
            dead = store.get_session(ghost)
            assert "stopped renewing its lease" in dead.end_reason
            entry = store.list_audit(session_id=ghost, action="interrupt").items[0]
            assert entry.actor == f"replica:{me}" and entry.detail["lease_holder"] == "ghost"
            time.sleep(2 * short_lease)  # no frames all along: only the timer renewed it
            alive = store.get_session(sid)
            assert alive.state is SessionState.RECORDING and alive.lease_holder == me
            assert alive.lease_until is not None and alive.lease_until > time.time()
            assert alive.n_frames <= 10
            stopped = http.post(f"/api/sessions/{sid}/stop")
            assert stopped.status_code == 200 and stopped.json()["state"] == "stopped", stopped.text
    assert REC.n_frames >= 10


# -- two replicas on one PostgreSQL and one Redis ------------------------------------------------



def api_replica(redis_url: str, prefix: str, store: PostgresStore | SqliteStore) -> tuple[str, FastAPI]:
    """An API-only replica (no camera) sharing ``store``'s database and the Redis: (name, app)."""
    name = instance()
    settings = Settings(instance=name, no_auth=True, redis=redis_url, redis_prefix=prefix, source=NO_SOURCE)
    return name, create_app(settings=settings, store=store, source=NO_WORKER)


def recordable_on(http: httpx.Client, stream: str) -> dict[str, Any]:
    """``stream``'s entry in ``http``'s /api/streams once it is listed as recordable."""
    wait_for(lambda: (e := listed(http, stream)) is not None and e["recordable"] is True, 60,
             f"{stream} recordable in {http.base_url}'s /api/streams")
    entry = listed(http, stream)
    assert entry is not None
    return entry


def listed(http: httpx.Client, stream: str) -> dict[str, Any] | None:
    return next((dict(e) for e in http.get("/api/streams").json() if e["id"] == stream), None)


def send_frames(ws: ClientConnection, first: int, n: int) -> None:
    """Frames ``first .. first + n - 1`` of the squat recording at about 60 Hz."""
    for k in range(first, first + n):
        ws.send(rot_frame(k))
        time.sleep(1 / 60)


def test_a_session_created_on_b_for_a_stream_on_a_is_recorded_by_a_and_read_on_both(
        tmp_path: Path, pg_url: str, redis_url: str, prefix: str) -> None:
    # one data directory: both replicas read the same audit subject key (docs/store.md)
    with closing(PostgresStore(pg_url, data_dir=tmp_path / "data")) as store_a, \
            closing(PostgresStore(pg_url, data_dir=tmp_path / "data")) as store_b:
        name_a, a = api_replica(redis_url, prefix, store_a)
        _, b = api_replica(redis_url, prefix, store_b)
        with running(a) as addr_a, running(b) as addr_b, \
                httpx.Client(base_url=f"http://{addr_a}", timeout=30) as http_a, \
                httpx.Client(base_url=f"http://{addr_b}", timeout=30) as http_b, \
                ingest(addr_a, "patient-15") as patient:
            assert recordable_on(http_b, "patient-15")["replica"] == name_a
            made = create(http_b, "patient-15")  # on B, for A's stream: created by A
            sid = made["id"]
            assert made["state"] == "created" and made["provenance"]["replica"] == name_a
            assert started_when_ready(http_b, sid)["state"] == "recording"
            assert store_b.get_session(sid).lease_holder == name_a  # A records it, under its lease
            assert sid in a.state.runtime.recordings and sid not in b.state.runtime.recordings
            send_frames(patient, 10, 60)
            wait_for(lambda: store_b.get_session(sid).n_frames >= 30, 30, "A to record the frames")
            refused = http_b.delete(f"/api/sessions/{sid}")  # recorded on A: not deleted under it
            assert refused.status_code == 409 and "stop the session" in refused.json()["detail"]
            stopped = http_b.post(f"/api/sessions/{sid}/stop")  # on B: A stops it
            assert stopped.status_code == 200 and stopped.json()["state"] == "stopped", stopped.text
            assert sid not in a.state.runtime.recordings
            on_a = http_a.get(f"/api/sessions/{sid}/summary")
            on_b = http_b.get(f"/api/sessions/{sid}/summary")
            assert on_a.status_code == on_b.status_code == 200, (on_a.text, on_b.text)
            assert on_a.json() == on_b.json() and on_a.json()["channels"]
            again = http_b.post(f"/api/sessions/{sid}/start")  # A's answer, relayed: already stopped
            assert again.status_code == 409 and "stopped" in again.json()["detail"]
            assert http_b.post("/api/sessions", json={"subject": "P15", "consent": CONSENT,
                                                      "stream": "nowhere"}).status_code == 404


def test_a_session_created_on_b_for_as_camera_stream_is_recorded_by_a(
        tmp_path: Path, pg_url: str, redis_url: str, prefix: str) -> None:
    """B lists A's camera as ``live-<A>`` (recordable); a session created on B under that name is
    created and recorded by A on its own ``live`` stream."""
    squat = Path(__file__).resolve().parents[2] / "examples" / "squat_soma.npz"
    camera = WorkerConfig(source=f"replay:{squat}", table="soma_gemx", loop=True)
    with closing(PostgresStore(pg_url, data_dir=tmp_path / "data")) as store_a, \
            closing(PostgresStore(pg_url, data_dir=tmp_path / "data")) as store_b:
        name_a = instance()
        a = create_app(settings=Settings(instance=name_a, no_auth=True, redis=redis_url, redis_prefix=prefix,
                                         source="auto"), store=store_a, source=camera)
        _, b = api_replica(redis_url, prefix, store_b)
        with running(a) as _addr_a, running(b) as addr_b, \
                httpx.Client(base_url=f"http://{addr_b}", timeout=30) as http_b:
            shared = f"live-{name_a}"
            assert recordable_on(http_b, shared)["replica"] == name_a
            made = create(http_b, shared)
            sid = made["id"]
            assert made["provenance"]["replica"] == name_a and made["provenance"]["stream"] == "live"
            assert started_when_ready(http_b, sid)["state"] == "recording"
            assert sid in a.state.runtime.recordings and store_b.get_session(sid).lease_holder == name_a
            wait_for(lambda: store_b.get_session(sid).n_frames >= 10, 30, "A to record its camera's frames")
            stopped = http_b.post(f"/api/sessions/{sid}/stop")
            assert stopped.status_code == 200 and stopped.json()["state"] == "stopped", stopped.text


def test_killing_the_recording_replica_interrupts_its_session_and_b_serves_on(
        tmp_path: Path, pg_url: str, redis_url: str, prefix: str) -> None:
    """A is a process of its own, killed with SIGKILL while recording a session created on B: B's
    sweep marks the session interrupted once A's lease has run out, and B serves on."""
    with closing(PostgresStore(pg_url, data_dir=tmp_path / "b")) as store_b:
        _, b = api_replica(redis_url, prefix, store_b)
        name_a = instance()
        args = ["--no-auth", "--instance", name_a, "--source", "none", "--database", pg_url,
                "--data-dir", str(tmp_path / "b"), "--redis", redis_url, "--redis-prefix", prefix,
                "--log-level", "warning"]
        with replica_process(args) as (proc, addr_a), running(b) as addr_b, \
                httpx.Client(base_url=f"http://{addr_b}", timeout=30) as http_b:  # A: up to 120 s to start
            wait_for(lambda: _answers(addr_a), 120, "replica A to start")
            with ingest(addr_a, "patient-16") as patient:
                recordable_on(http_b, "patient-16")
                sid = create(http_b, "patient-16")["id"]
                started_when_ready(http_b, sid)
                send_frames(patient, 10, 30)
                wait_for(lambda: store_b.get_session(sid).n_frames >= 10, 30, "A to record frames")
                os.killpg(proc.pid, signal.SIGKILL)  # no goodbye, no lease given back
                killed = time.time()
                proc.wait(10)
            lease = store_b.get_session(sid).lease_until
            assert lease is not None
            if lease - time.time() > 3:  # A's lease still runs: A cannot answer, B says so
                refused = http_b.post(f"/api/sessions/{sid}/stop")
                assert refused.status_code == 503 and name_a in refused.json()["detail"], refused.text
            wait_for(lambda: store_b.get_session(sid).state is SessionState.INTERRUPTED,
                     RECORDING_LEASE_S + 30, "B's sweep to interrupt A's recording")
            took = time.time() - killed
            print(f"\nSIGKILL to A -> its session interrupted by B's sweep after {took:.1f} s")
            dead = store_b.get_session(sid)
            assert "stopped renewing its lease" in dead.end_reason and dead.n_frames >= 10
            assert took <= RECORDING_LEASE_S + 30  # the lease, a sweep period, a loaded machine
            entry = store_b.list_audit(session_id=sid, action="interrupt").items[0]
            assert entry.detail["lease_holder"] == name_a
            assert http_b.get("/health").json()["status"] == "ok"  # B serves everything else
            assert http_b.get(f"/api/sessions/{sid}").json()["state"] == "interrupted"
            summary = http_b.get(f"/api/sessions/{sid}/summary")  # what A stored is kept
            assert summary.status_code == 200 and summary.json()["channels"], summary.text
            with ingest(addr_b, "patient-17") as here:  # and records its own streams
                own = create(http_b, "patient-17")["id"]
                started_when_ready(http_b, own)
                send_frames(here, 10, 30)
                stopped = http_b.post(f"/api/sessions/{own}/stop")
                assert stopped.status_code == 200 and stopped.json()["n_frames"] >= 1, stopped.text


def _answers(addr: str) -> bool:
    try:
        return httpx.get(f"http://{addr}/health", timeout=5).json()["status"] == "ok"
    except (httpx.HTTPError, ValueError, KeyError):
        return False


# -- an invite's session resumed on another replica ------------------------------------------------

LANDMARKS = {"type": "hello", "protocol": 1, "kind": "landmarks"}
FIGURE = stick_figure(0.0, knee_flex_r=40.0, hip_flex_r=20.0)


@contextmanager
def patient(addr: str, token: str) -> Iterator[ClientConnection]:
    """The patient's page on replica ``addr``: an ingest connection with the invite, past ``ready``."""
    with connect(f"ws://{addr}/ws/ingest?invite={token}", max_queue=None) as ws:
        ws.send(json.dumps(LANDMARKS))
        doc = json.loads(ws.recv(timeout=30))
        assert doc["type"] == "ready", doc
        yield ws


def send_landmarks(ws: ClientConnection, t0: float, n: int = 30) -> None:
    """``n`` landmark frames at 30 Hz from page time ``t0``, paced as a page sends them."""
    for k in range(n):
        ws.send(landmark_frame(t0 + k / 30, FIGURE))
        time.sleep(1 / 30)


def invited_session(store: PostgresStore) -> tuple[str, str]:
    """A session (made in the store: API-only replicas have no live stream to make it on) and an
    ingest invite for it: (session id, token)."""
    sid = store.create_session(subject="P18", exercise="squats", consent=CONSENT,
                               provenance={"created_by": "key:test"}).id
    return sid, store.create_invite(sid, ttl_s=600,
                                    scopes=frozenset({InviteScope.INGEST, InviteScope.FINISH}))[1]


def test_a_patient_reconnecting_to_another_replica_resumes_the_session_there(
        tmp_path: Path, pg_url: str, redis_url: str, prefix: str) -> None:
    with closing(PostgresStore(pg_url, data_dir=tmp_path / "data")) as store_a, \
            closing(PostgresStore(pg_url, data_dir=tmp_path / "data")) as store_b:
        name_a, a = api_replica(redis_url, prefix, store_a)
        name_b, b = api_replica(redis_url, prefix, store_b)
        with running(a) as addr_a, running(b) as addr_b, \
                httpx.Client(base_url=f"http://{addr_b}", timeout=30) as http_b:
            sid, token = invited_session(store_a)
            with patient(addr_a, token) as ws:  # the patient's page lands on A
                send_landmarks(ws, 0.0)
                wait_for(lambda: store_a.get_session(sid).n_frames >= 20, 15, "A to record")
                assert store_a.get_session(sid).lease_holder == name_a
            wait_for(lambda: store_a.get_session(sid).state is SessionState.WAITING, 15, "the wait")
            assert sid not in a.state.runtime.recordings  # A let it go: any replica may resume it
            before = store_a.get_session(sid).n_frames
            with patient(addr_b, token) as ws:  # the page reconnects, through the balancer, to B
                send_landmarks(ws, 5.0)
                wait_for(lambda: store_b.get_session(sid).n_frames >= before + 20, 15, "B to record")
                resumed = store_b.get_session(sid)
                assert resumed.state is SessionState.RECORDING and resumed.lease_holder == name_b
                assert sid in b.state.runtime.recordings and sid not in a.state.runtime.recordings
                ws.send(json.dumps({"type": "finish"}))
                assert closed_with(ws)[0] == 1000
            wait_for(lambda: store_b.get_session(sid).state is SessionState.STOPPED, 15, "the finish")
            t = store_b.read_series(sid).t
            assert bool(np.all(np.diff(t) > 0)) and float(np.max(np.diff(t))) > 3.0  # the gap shows
            wait_for(lambda: store_b.get_summary(sid) is not None, 15, "the summary")
            actions = [e.action for e in store_b.list_audit(session_id=sid, limit=50).items]
            assert {"start", "wait", "resume", "stop"} <= set(actions), actions
            assert http_b.get(f"/api/sessions/{sid}/summary").status_code == 200


def test_after_the_grace_any_replicas_sweep_ends_the_waiting_session(
        tmp_path: Path, pg_url: str, redis_url: str, prefix: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """The replica that paused the session stops before the grace runs out (its timer with it):
    the other replica's sweep ends the session at its deadline, stopped and summarised."""
    monkeypatch.setattr(recording, "GRACE_S", 2.0)
    with closing(PostgresStore(pg_url, data_dir=tmp_path / "data")) as store_a, \
            closing(PostgresStore(pg_url, data_dir=tmp_path / "data")) as store_b:
        _, a = api_replica(redis_url, prefix, store_a)
        name_b, b = api_replica(redis_url, prefix, store_b)
        with running(b), ExitStack() as replica_a:
            addr_a = replica_a.enter_context(running(a))
            sid, token = invited_session(store_a)
            with patient(addr_a, token) as ws:
                send_landmarks(ws, 0.0)
                wait_for(lambda: store_a.get_session(sid).n_frames >= 20, 15, "A to record")
            wait_for(lambda: store_a.get_session(sid).state is SessionState.WAITING, 15, "the wait")
            replica_a.close()  # A goes, its grace timer with it; the session stays waiting
            assert store_b.get_session(sid).state is SessionState.WAITING
            wait_for(lambda: store_b.get_session(sid).state is SessionState.STOPPED, 30, "B's sweep")
            wait_for(lambda: store_b.get_summary(sid) is not None, 15, "the summary")
            stop = store_b.list_audit(session_id=sid, action="stop").items[0]
            assert "did not reconnect" in stop.detail["reason"]
            assert b.state.runtime.bus.replica == name_b and sid not in b.state.runtime.recordings


def test_a_second_connection_on_another_replica_takes_the_recording_over(
        tmp_path: Path, pg_url: str, redis_url: str, prefix: str) -> None:
    """The patient's page on A is left open (a half-open socket after a network change) and the
    page connects again, to B: A hands the recording over and closes its connection with 1008
    "taken over by another connection", as one replica does for two connections; B records on."""
    with closing(PostgresStore(pg_url, data_dir=tmp_path / "data")) as store_a, \
            closing(PostgresStore(pg_url, data_dir=tmp_path / "data")) as store_b:
        name_a, a = api_replica(redis_url, prefix, store_a)
        name_b, b = api_replica(redis_url, prefix, store_b)
        with running(a) as addr_a, running(b) as addr_b:
            wait_for(lambda: listens_for_commands(redis_url, prefix, name_a), 30, "A to answer commands")
            sid, token = invited_session(store_a)
            with patient(addr_a, token) as first:
                send_landmarks(first, 0.0)
                wait_for(lambda: store_a.get_session(sid).n_frames >= 20, 15, "A to record")
                with patient(addr_b, token) as second:
                    send_landmarks(second, 2.0, 10)  # the first frame asks A; a later one resumes here
                    assert closed_with(first, timeout=30) == (1008, "taken over by another connection")
                    before = store_b.get_session(sid).n_frames
                    send_landmarks(second, 3.0)
                    wait_for(lambda: store_b.get_session(sid).n_frames >= before + 20, 15, "B to record")
                    moved = store_b.get_session(sid)
                    assert moved.state is SessionState.RECORDING and moved.lease_holder == name_b
                    assert sid in b.state.runtime.recordings and sid not in a.state.runtime.recordings
                    second.send(json.dumps({"type": "finish"}))
                    assert closed_with(second)[0] == 1000
            wait_for(lambda: store_b.get_session(sid).state is SessionState.STOPPED, 15, "the finish")
            handover = store_b.list_audit(session_id=sid, action="handover").items[0]
            assert handover.actor == f"replica:{name_a}" and handover.detail["to"] == name_b
            assert bool(np.all(np.diff(store_b.read_series(sid).t) > 0))


def listens_for_commands(redis_url: str, prefix: str, replica: str) -> bool:
    """Whether ``replica`` has subscribed to its command channel (service/server/bus/commands.py)."""
    client = redis.Redis.from_url(redis_url)
    try:
        channel = f"{prefix}cmd:{replica}"
        return bool(dict(client.pubsub_numsub(channel)).get(channel.encode(), 0))
    finally:
        client.close()


def test_commands_fail_with_503_while_redis_restarts_and_recording_goes_on(tmp_path: Path) -> None:
    """A throwaway Redis is killed while A records a session made on B: B's stop answers 503 with
    the reason, A keeps recording (the lease is in the database), and once Redis is back and A has
    subscribed again, B's stop reaches A."""
    port = free_port()
    url = f"redis://127.0.0.1:{port}"
    with throwaway_redis(port) as server, closing(SqliteStore(tmp_path / "data")) as store:
        name_a, a = api_replica(url, "restart:", store)  # one database, as replicas share one
        _, b = api_replica(url, "restart:", store)
        with running(a) as addr_a, running(b) as addr_b, \
                httpx.Client(base_url=f"http://{addr_b}", timeout=30) as http_b, \
                ingest(addr_a, "patient-19") as ws:
            recordable_on(http_b, "patient-19")
            sid = create(http_b, "patient-19")["id"]
            started_when_ready(http_b, sid)
            server.kill()  # Redis goes, with the subscriptions and anything in flight
            server.wait(10)
            refused = http_b.post(f"/api/sessions/{sid}/stop")
            assert refused.status_code == 503 and "Redis" in refused.json()["detail"], refused.text
            nowhere = http_b.post("/api/sessions", json={"subject": "P19", "consent": CONSENT,
                                                         "stream": "patient-19"})
            assert nowhere.status_code == 503, nowhere.text  # not a 404: the registry is away
            before = store.get_session(sid).n_frames
            send_frames(ws, 10, 40)
            wait_for(lambda: store.get_session(sid).n_frames >= before + 20, 30, "A to record on")
            assert store.get_session(sid).state is SessionState.RECORDING
            with throwaway_redis(port):  # back, empty
                wait_for(lambda: listens_for_commands(url, "restart:", name_a), 30, "A to subscribe again")
                stopped = http_b.post(f"/api/sessions/{sid}/stop")
                assert stopped.status_code == 200 and stopped.json()["state"] == "stopped", stopped.text
