"""Ingest sockets follow their grant, against a real uvicorn: a ``/ws/ingest`` socket opened with a
key (or its ticket) is closed within a second of the key's revocation, one opened with an invite
within a second of the invite's expiry (and its session stops recording, as when the patient's
connection closes); each with an ``error`` giving the reason, then 1008. ``/ws/camera`` runs the
same code (``link.run_link``); it is not started here (its MediaPipe worker is slow to start).

Each failed on the code before ingest grants (issue 12, finding 2: "invite expiry and key
revocation are never re-checked on open sockets").
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import httpx
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

from service.store import InviteScope, Role, SqliteStore
from tests.service.ingest_clients import landmark_frame, rot_frame, soma_hello
from tests.service.serving import CONSENT, bearer, wait_for
from tests.service.stick_figures import stick_figure

ROOT = Path(__file__).resolve().parents[2]
SQUAT = ROOT / "examples" / "squat_soma.npz"
WITHIN_S = 1.0  # the property: an open socket is closed within a second of losing its grant


def ready(ws: ClientConnection, hello: dict[str, object]) -> None:
    ws.send(json.dumps(hello))
    doc = json.loads(ws.recv(timeout=30))
    assert doc["type"] == "ready", doc


def closed_after(ws: ClientConnection, timeout: float) -> tuple[float, list[dict[str, object]]]:
    """Read until the server closes ``ws``: the monotonic time it closed and its JSON messages."""
    docs: list[dict[str, object]] = []
    deadline = time.monotonic() + timeout
    try:
        while time.monotonic() < deadline:
            message = ws.recv(timeout=max(0.01, deadline - time.monotonic()))
            if isinstance(message, str):
                docs.append(json.loads(message))
    except ConnectionClosed:
        return time.monotonic(), docs
    except TimeoutError:
        pass
    raise AssertionError(f"the socket stayed open for {timeout} s; messages: {docs[-3:]}")


def test_a_revoked_key_closes_its_ingest_sockets_within_a_second(
        server: tuple[str, httpx.Client], store: SqliteStore) -> None:
    """A device key's rotations stream, opened with the key and with its ticket, ends when the key
    is revoked (in the store: the re-check finds it); another key's stream goes on."""
    addr, http = server
    record, kiosk = store.create_api_key(name="kiosk", role=Role.DEVICE)
    other = store.create_api_key(name="kiosk 2", role=Role.DEVICE)[1]
    ticket = http.post("/api/tickets", json={"path": "/ws/ingest"}, headers=bearer(kiosk))
    assert ticket.status_code == 200, ticket.text
    with connect(f"ws://{addr}/ws/ingest", additional_headers=bearer(kiosk)) as by_key, \
            connect(f"ws://{addr}/ws/ingest?ticket={ticket.json()['ticket']}") as by_ticket, \
            connect(f"ws://{addr}/ws/ingest", additional_headers=bearer(other)) as bystander:
        for ws in (by_key, by_ticket, bystander):
            ready(ws, soma_hello())
            ws.send(rot_frame(0))
        store.revoke_api_key(record.id)
        revoked = time.monotonic()
        for ws in (by_key, by_ticket):
            at, docs = closed_after(ws, 5.0)
            assert at - revoked < WITHIN_S
            assert ws.close_code == 1008 and "revoked" in (ws.close_reason or ""), ws.close_reason
            errors = [d for d in docs if d["type"] == "error"]
            assert errors and errors[-1]["seq"] is None and "revoked" in str(errors[-1]["reason"])
        for k in range(1, 4):  # another key's stream goes on
            bystander.send(rot_frame(k))
        bystander.ping().wait(5)
    assert http.get("/api/streams", headers=bearer(kiosk)).status_code == 401


def test_an_expired_invite_closes_its_ingest_socket_and_its_session_stops_recording(
        server: tuple[str, httpx.Client], store: SqliteStore) -> None:
    """A patient's landmark stream (an invite with the ingest scope) records its session; when the
    invite expires the socket is closed within a second and the recording ends, as when the
    patient's connection closes."""
    addr, http = server
    clinician = store.create_api_key(name="Dr E", role=Role.CLINICIAN)[1]
    created = http.post("/api/sessions", headers=bearer(clinician),
                        json={"subject": "P8", "exercise": "squats", "consent": CONSENT})
    assert created.status_code == 201, created.text
    sid = created.json()["id"]
    invite, token = store.create_invite(sid, ttl_s=4.0, scopes=frozenset({InviteScope.INGEST}))
    figure = stick_figure(0.0, knee_flex_r=40.0, hip_flex_r=20.0)
    with connect(f"ws://{addr}/ws/ingest?invite={token}") as ws:
        ready(ws, {"type": "hello", "protocol": 1, "kind": "landmarks"})
        for k in range(30):
            ws.send(landmark_frame(k / 30, figure))
        wait_for(lambda: store.get_session(sid).state.value == "recording", 10.0, "the invite's recording")
        assert time.time() < invite.expires_at, "the machine is too slow for this ttl"
        _, docs = closed_after(ws, 8.0)
        late = time.time() - invite.expires_at
        assert -0.05 < late < WITHIN_S, late
        assert ws.close_code == 1008 and "expired" in (ws.close_reason or ""), ws.close_reason
        errors = [d for d in docs if d["type"] == "error"]
        assert errors and errors[-1]["seq"] is None and "expired" in str(errors[-1]["reason"])
    wait_for(lambda: store.get_session(sid).state.value == "stopped", 5.0, "the session's stop")
    assert store.get_session(sid).n_frames >= 1
