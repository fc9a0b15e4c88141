"""Sockets follow their grant, against a real uvicorn: a session's socket ends when the session
stops; a revoked key or an expired invite closes its open sockets within a second. And the
ticket book is safe to use from the thread pool and the loop at once.

Each failed on the code before ``service.server.grants`` (issue 12, findings 2 and 10).
"""

from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path

import httpx
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

from service.server.access import Access, TicketBook
from service.store import Role, SqliteStore
from tests.service.serving import CONSENT, bearer

ROOT = Path(__file__).resolve().parents[2]
SQUAT = ROOT / "examples" / "squat_soma.npz"
WITHIN_S = 1.0  # the property: an open socket is closed within a second of losing its grant


def recording(http: httpx.Client, key: str) -> str:
    """A session created and started by ``key`` on the service's own stream."""
    created = http.post("/api/sessions", headers=bearer(key),
                        json={"subject": "P9", "exercise": "squats", "consent": CONSENT})
    assert created.status_code == 201, created.text
    sid: str = created.json()["id"]
    started = http.post(f"/api/sessions/{sid}/start", headers=bearer(key))
    assert started.status_code == 200, started.text
    return sid


def closed_after(ws: ClientConnection, timeout: float) -> tuple[float, list[str]]:
    """Read until the server closes ``ws``: the monotonic time it closed and its text messages."""
    texts: list[str] = []
    deadline = time.monotonic() + timeout
    try:
        while time.monotonic() < deadline:
            message = ws.recv(timeout=max(0.01, deadline - time.monotonic()))
            if isinstance(message, str):
                texts.append(message)
    except ConnectionClosed:
        return time.monotonic(), texts
    except TimeoutError:
        pass
    raise AssertionError(f"the socket stayed open for {timeout} s; text messages: {texts[-3:]}")


def test_a_session_socket_ends_with_an_end_message_when_the_session_stops(
        server: tuple[str, httpx.Client], store: SqliteStore) -> None:
    """Finding 2: after stop, the socket stops delivering the (clinic camera's) frames."""
    addr, http = server
    kiosk = store.create_api_key(name="kiosk", role=Role.DEVICE)[1]
    sid = recording(http, kiosk)
    with connect(f"ws://{addr}/ws/sessions/{sid}", additional_headers=bearer(kiosk)) as ws:
        assert json.loads(ws.recv(timeout=30))["type"] == "hello"
        ws.recv(timeout=30)  # a frame: it is live
        assert http.post(f"/api/sessions/{sid}/stop", headers=bearer(kiosk)).status_code == 200
        stopped = time.monotonic()
        at, texts = closed_after(ws, 5.0)
        assert at - stopped < WITHIN_S
        ends = [json.loads(t) for t in texts if json.loads(t)["type"] == "end"]
        assert ends and ends[-1]["session"] == sid and "stopped" in ends[-1]["reason"]
        assert ws.close_code == 1000, (ws.close_code, ws.close_reason)


def test_a_revoked_key_closes_its_open_sockets_within_a_second(
        server: tuple[str, httpx.Client], store: SqliteStore) -> None:
    """Finding 2: revocation reaches open sockets, opened with the key or with its ticket."""
    addr, http = server
    record, clinician = store.create_api_key(name="Dr B", role=Role.CLINICIAN)
    other = store.create_api_key(name="Dr C", role=Role.CLINICIAN)[1]
    sid = recording(http, clinician)
    ticket = http.post("/api/tickets", json={"path": "/ws/live"}, headers=bearer(clinician)).json()["ticket"]
    with connect(f"ws://{addr}/ws/live", additional_headers=bearer(clinician)) as live, \
            connect(f"ws://{addr}/ws/live?ticket={ticket}") as by_ticket, \
            connect(f"ws://{addr}/ws/sessions/{sid}", additional_headers=bearer(clinician)) as watching, \
            connect(f"ws://{addr}/ws/live", additional_headers=bearer(other)) as bystander:
        for ws in (live, by_ticket, watching, bystander):
            assert json.loads(ws.recv(timeout=30))["type"] == "hello"
        store.revoke_api_key(record.id)
        revoked = time.monotonic()
        for ws in (live, by_ticket, watching):
            at, _ = closed_after(ws, 5.0)
            assert at - revoked < WITHIN_S
            assert ws.close_code == 1008 and "revoked" in (ws.close_reason or ""), ws.close_reason
        bystander.recv(timeout=5)  # another key's socket goes on
    assert http.get("/api/streams", headers=bearer(clinician)).status_code == 401
    http.post(f"/api/sessions/{sid}/stop", headers=bearer(other))


def test_an_expired_invite_closes_its_open_socket_within_a_second(
        server: tuple[str, httpx.Client], store: SqliteStore) -> None:
    """Finding 2: an invite's expiry is checked on its open sockets, not only at the handshake."""
    addr, http = server
    clinician = store.create_api_key(name="Dr D", role=Role.CLINICIAN)[1]
    sid = recording(http, clinician)
    invite = http.post(f"/api/sessions/{sid}/invites", headers=bearer(clinician),
                       json={"ttl_s": 3.0, "scopes": ["stream"]})
    assert invite.status_code == 201, invite.text
    expires_at = invite.json()["expires_at"]
    with connect(f"ws://{addr}/ws/sessions/{sid}?invite={invite.json()['token']}") as ws:
        assert json.loads(ws.recv(timeout=30))["type"] == "hello"
        closed_after(ws, 8.0)
        late = time.time() - expires_at
        assert -0.05 < late < WITHIN_S, late
        assert ws.close_code == 1008 and "expired" in (ws.close_reason or ""), ws.close_reason
    http.post(f"/api/sessions/{sid}/stop", headers=bearer(clinician))


def test_the_ticket_book_is_safe_from_many_threads() -> None:
    """Finding 10: tickets are issued in the thread pool and redeemed on the loop at once."""
    now = [0.0]
    book = TicketBook(ttl_s=1e-3, clock=lambda: now[0])
    errors: list[BaseException] = []
    redeemed = [0]
    access = Access(role="clinician", actor="key:abc")

    def churn(n: int) -> None:
        try:
            for i in range(n):
                now[0] += 1e-4  # tickets keep expiring, so every call walks the book
                token = book.issue(access, f"/ws/p{i % 7}")
                if book.redeem(token, f"/ws/p{i % 7}") is not None:
                    redeemed[0] += 1
        except BaseException as exc:  # what a racing thread raises is the finding
            errors.append(exc)

    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)
    try:
        threads = [threading.Thread(target=churn, args=(4000,)) for _ in range(8)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    finally:
        sys.setswitchinterval(old)
    assert errors == []
    assert redeemed[0] > 0
