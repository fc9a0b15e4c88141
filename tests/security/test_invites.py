"""Invites for real patients, against a real uvicorn (issue 12, finding 3): one ingest connection per
invite at a time (a new one takes over: the old one is closed with 1008 "taken over by another
connection" and the recording goes on on the new one); a closed connection leaves the session
WAITING for the same invite to reconnect within the grace (``recording.GRACE_S``), and the frames go
on in the same session; only a stop, the invite's ``finish`` message or the grace running out ends
it (stopped and summarised). A waiting session survives a server restart until its deadline.

Each failed on the code before: a second connection recorded nothing and left the first one open,
and closing any connection stopped the session at once.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx
import numpy as np
import pytest
from fastapi import FastAPI
from websockets.exceptions import InvalidStatus
from websockets.sync.client import ClientConnection, connect

from service.capture.supervisor import WorkerConfig
from service.server.app import create_app
from service.server.sessions import recording
from service.server.settings import Settings
from service.store import InviteScope, Role, SessionState, SqliteStore
from tests.service.ingest_clients import closed_with, landmark_frame
from tests.service.serving import CONSENT, bearer, instance, running, wait_for, wait_ready
from tests.service.stick_figures import stick_figure

SQUAT = Path(__file__).resolve().parents[2] / "examples" / "squat_soma.npz"
HELLO = {"type": "hello", "protocol": 1, "kind": "landmarks"}
FIGURE = stick_figure(0.0, knee_flex_r=40.0, hip_flex_r=20.0)


def invited(http: httpx.Client, store: SqliteStore,
            scopes: frozenset[InviteScope] = frozenset({InviteScope.INGEST, InviteScope.FINISH})
            ) -> tuple[str, str]:
    """A clinician's new session and an ingest invite for it: (session id, token)."""
    clinician = store.create_api_key(name="Dr I", role=Role.CLINICIAN)[1]
    created = http.post("/api/sessions", headers=bearer(clinician),
                        json={"subject": "P12", "exercise": "squats", "consent": CONSENT})
    assert created.status_code == 201, created.text
    sid = created.json()["id"]
    _, token = store.create_invite(sid, ttl_s=600, scopes=scopes)
    return sid, token


@contextmanager
def patient(addr: str, token: str) -> Iterator[ClientConnection]:
    """The patient's page: an ingest connection with the invite, past its ``ready``. It buffers
    whatever comes back (a page reads everything): with websockets' default ``max_queue`` the
    client stops reading once 16 angle frames are unread, the server's close reply waits behind
    them, and every close took the client's whole 10 s close timeout."""
    with connect(f"ws://{addr}/ws/ingest?invite={token}", max_queue=None) as ws:
        ws.send(json.dumps(HELLO))
        doc = json.loads(ws.recv(timeout=30))
        assert doc["type"] == "ready", doc
        yield ws


def send(ws: ClientConnection, t0: float, n: int = 30) -> None:
    """``n`` frames at 30 Hz, paced as a page sends them (ingest keeps only the newest of a burst)."""
    for k in range(n):
        ws.send(landmark_frame(t0 + k / 30, FIGURE))
        time.sleep(1 / 30)


def state(store: SqliteStore, sid: str) -> SessionState:
    return store.get_session(sid).state


#: frames of 30 that a loaded machine may skip as stale (ingest degrades to latest-wins past
#: ``pump.MAX_AGE_S``); a threshold of 30 k - SKIPPABLE after k sends still proves that the k-th
#: connection recorded frames, since the earlier ones sent at most 30 (k - 1)
SKIPPABLE = 10


def frames(store: SqliteStore, sid: str, n: int, what: str) -> None:
    """Wait until the session holds the frames of ``n`` sent, less what ingest may skip."""
    wait_for(lambda: store.get_session(sid).n_frames >= n - SKIPPABLE, 10.0, what)


def summarised(store: SqliteStore, sid: str) -> None:
    """The summary follows the stop (computed right after it)."""
    wait_for(lambda: store.get_summary(sid) is not None, 10.0, "the summary")


def finish(ws: ClientConnection) -> tuple[int | None, str]:
    ws.send(json.dumps({"type": "finish"}))
    return closed_with(ws)


def test_a_second_connection_with_the_same_invite_takes_over(
        server: tuple[str, httpx.Client], store: SqliteStore) -> None:
    addr, http = server
    sid, token = invited(http, store)
    with patient(addr, token) as first:
        send(first, 0.0)
        frames(store, sid, 30, "the first connection's frames")
        # the first is left open, as a half-open socket after a network drop would be
        with patient(addr, token) as second:
            code, reason = closed_with(first)
            assert (code, reason) == (1008, "taken over by another connection")
            send(second, 2.0)
            frames(store, sid, 60, "the second connection's frames, in the same session")
            assert state(store, sid) is SessionState.RECORDING
            assert finish(second)[0] == 1000
    wait_for(lambda: state(store, sid) is SessionState.STOPPED, 5.0, "the finish")
    stored = store.get_session(sid)
    # the newest frame is always processed: the last one sent is the last one stored
    assert 60 - SKIPPABLE <= stored.n_frames <= 60 and stored.t_last == pytest.approx(2.0 + 29 / 30)
    summarised(store, sid)


def test_a_closed_connection_resumes_within_the_grace(
        server: tuple[str, httpx.Client], store: SqliteStore) -> None:
    addr, http = server
    sid, token = invited(http, store)
    with patient(addr, token) as ws:
        send(ws, 0.0)
        frames(store, sid, 30, "the frames before the drop")
    wait_for(lambda: state(store, sid) is SessionState.WAITING, 5.0, "the wait for a reconnection")
    waiting = store.get_session(sid)
    assert waiting.resume_until == pytest.approx(time.time() + recording.GRACE_S, abs=5.0)
    with patient(addr, token) as ws:
        send(ws, 5.0)
        frames(store, sid, 60, "the frames after the reconnection")
        assert state(store, sid) is SessionState.RECORDING
        assert store.get_session(sid).resume_until is None
        assert finish(ws)[0] == 1000
    wait_for(lambda: state(store, sid) is SessionState.STOPPED, 5.0, "the finish")
    t = store.read_series(sid).t
    gap = float(np.max(np.diff(t)))  # the drop shows, widened by at most the frames skipped around it
    assert 60 - SKIPPABLE <= len(t) <= 60 and 5.0 - 29 / 30 - 1e-6 <= gap <= 5.0 - 29 / 30 + SKIPPABLE / 30


def test_the_grace_running_out_stops_and_summarises_the_session(
        server: tuple[str, httpx.Client], store: SqliteStore, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(recording, "GRACE_S", 1.0)
    addr, http = server
    sid, token = invited(http, store)
    with patient(addr, token) as ws:
        send(ws, 0.0)
        frames(store, sid, 30, "the frames before the drop")
    wait_for(lambda: state(store, sid) is SessionState.WAITING, 5.0, "the wait")
    wait_for(lambda: state(store, sid) is SessionState.STOPPED, 5.0, "the end of the grace")
    summarised(store, sid)
    with pytest.raises(InvalidStatus), patient(addr, token):  # the link is spent: the session ended
        pass


def test_finish_ends_the_session_at_once(server: tuple[str, httpx.Client], store: SqliteStore) -> None:
    addr, http = server
    sid, token = invited(http, store)
    with patient(addr, token) as ws:
        send(ws, 0.0)
        frames(store, sid, 30, "the frames")
        code, reason = finish(ws)
    assert code == 1000 and "finished" in reason
    wait_for(lambda: state(store, sid) is SessionState.STOPPED, 2.0, "the finish")
    summarised(store, sid)
    assert 30 - SKIPPABLE <= store.get_session(sid).n_frames <= 30


def test_finish_needs_the_finish_scope(server: tuple[str, httpx.Client], store: SqliteStore) -> None:
    """An invite without ``finish`` (e.g. a link the clinician ends) is answered with an error
    naming the scope; the connection and the recording go on."""
    addr, http = server
    sid, token = invited(http, store, frozenset({InviteScope.INGEST}))
    with patient(addr, token) as ws:
        send(ws, 0.0)
        frames(store, sid, 30, "the frames")
        ws.send(json.dumps({"type": "finish"}))
        doc: dict[str, object] = {}
        while doc.get("type") != "error":  # angle frames (binary) come first
            msg = ws.recv(timeout=10)
            doc = json.loads(msg) if isinstance(msg, str) else {}
        assert "'finish' scope" in doc["reason"], doc
        send(ws, 1.0)
        frames(store, sid, 60, "frames after the refused finish")
    assert state(store, sid) is not SessionState.STOPPED


def test_the_invite_route_checks_finish_needs_ingest(server: tuple[str, httpx.Client],
                                                     store: SqliteStore) -> None:
    _, http = server
    clinician = store.create_api_key(name="Dr F", role=Role.CLINICIAN)[1]
    sid = http.post("/api/sessions", headers=bearer(clinician),
                    json={"subject": "P13", "exercise": "squats", "consent": CONSENT}).json()["id"]
    bad = http.post(f"/api/sessions/{sid}/invites", headers=bearer(clinician),
                    json={"scopes": ["stream", "finish"]})
    assert bad.status_code == 422 and "'finish' needs 'ingest'" in bad.text, bad.text
    made = http.post(f"/api/sessions/{sid}/invites", headers=bearer(clinician), json={})
    assert made.status_code == 201 and made.json()["scopes"] == ["finish", "ingest", "stream"], made.text


def serve(store: SqliteStore) -> FastAPI:
    source = WorkerConfig(source=f"replay:{SQUAT}", table="soma_gemx", replay_speed=2.0, loop=True)
    return create_app(settings=Settings(instance=instance()), store=store, source=source)


def test_a_waiting_session_survives_a_restart_until_its_deadline(store: SqliteStore) -> None:
    sid, token = left_waiting(store)  # the shutdown left it resumable
    with running(serve(store)) as addr, httpx.Client(base_url=f"http://{addr}", timeout=30) as http:
        wait_ready(http)
        assert state(store, sid) is SessionState.WAITING  # not marked interrupted at start-up
        with patient(addr, token) as ws:
            send(ws, 0.0)  # a new page: its clock starts again; the frames go after the stored ones
            frames(store, sid, 60, "the frames after the restart")
            assert state(store, sid) is SessionState.RECORDING
            assert finish(ws)[0] == 1000
        wait_for(lambda: state(store, sid) is SessionState.STOPPED, 5.0, "the finish")
    t = store.read_series(sid).t
    assert 60 - SKIPPABLE <= len(t) <= 60 and bool(np.all(np.diff(t) > 0))


def left_waiting(store: SqliteStore) -> tuple[str, str]:
    """A session that a server, now stopped, left WAITING for its patient: (its id, the invite)."""
    with running(serve(store)) as addr, httpx.Client(base_url=f"http://{addr}", timeout=30) as http:
        wait_ready(http)
        sid, token = invited(http, store)
        with patient(addr, token) as ws:
            send(ws, 0.0)
            frames(store, sid, 30, "the frames before the drop")
        wait_for(lambda: state(store, sid) is SessionState.WAITING, 5.0, "the wait")
    assert state(store, sid) is SessionState.WAITING
    return sid, token


def test_a_waiting_session_past_its_deadline_at_start_up_is_stopped_and_summarised(
        store: SqliteStore, monkeypatch: pytest.MonkeyPatch) -> None:
    """The grace's timer died with the old process: the next start-up ends the session itself."""
    monkeypatch.setattr(recording, "GRACE_S", 1.0)
    sid, _ = left_waiting(store)
    time.sleep(1.2)  # past the deadline
    with running(serve(store)) as addr, httpx.Client(base_url=f"http://{addr}", timeout=30) as http:
        wait_ready(http)
        wait_for(lambda: state(store, sid) is SessionState.STOPPED, 5.0, "the end at start-up")
        summarised(store, sid)


def test_a_session_left_waiting_by_a_previous_process_can_be_stopped(store: SqliteStore) -> None:
    sid, _ = left_waiting(store)
    admin = store.create_api_key(name="admin", role=Role.ADMIN)[1]
    with running(serve(store)) as addr, httpx.Client(base_url=f"http://{addr}", timeout=30) as http:
        wait_ready(http)
        stopped = http.post(f"/api/sessions/{sid}/stop", headers=bearer(admin))
        assert stopped.status_code == 200, stopped.text
        assert stopped.json()["state"] == "stopped"
        summarised(store, sid)
