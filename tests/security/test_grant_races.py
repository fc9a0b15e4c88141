"""A revoked credential's socket ends within a second whatever the timing of the revocation: as a
frame's send completes, or between the handshake's check and the grant's registration.

The first failed on Python 3.11 before streams._stop: ``asyncio.wait_for`` (the sender's send of
each frame) dropped a cancellation that landed as the send completed, the sender waited for frames
that never came and the viewer waited on it for ever; seen once as a rare failure of
test_key_routes' revoked-invite test ("the socket stayed open for 5.0 s; text messages: []").
The second failed before Grants.recheck: a revocation that came before the registration found no
grant to end, and only the next re-check (here made an hour away) would have ended it.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import json
import time
from collections.abc import Callable, Coroutine, Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any, TypeVar, cast

import httpx
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from service.capture.supervisor import WorkerConfig
from service.server import streams
from service.server.app import create_app
from service.server.broadcast import Broadcaster
from service.server.grants import CLOSE_REVOKED, Grant, Grants
from service.server.live import LiveStream
from service.server.runtime import Runtime
from service.server.settings import Settings
from service.store import InviteScope, Role, SqliteStore
from tests.security.test_socket_grants import bearer, recording
from tests.service.serving import CONSENT, instance, running, wait_ready

SQUAT = Path(__file__).resolve().parents[2] / "examples" / "squat_soma.npz"
WITHIN_S = 1.0
# What the assertions allow: the product's second, plus slack for a loaded 2-core CI machine. The
# bugs these tests catch hang until the test's own timeouts (5 s here, an hour for the re-check),
# so the slack does not weaken them; test_key_routes.py asserts the second itself, revoking an
# established socket through the REST routes.
SLACK_S = 2.0
T = TypeVar("T")


def run_async(coro: Coroutine[Any, Any, T]) -> T:
    """``asyncio.run`` on a thread of its own: an earlier test (a browser driver, an ASGI
    client) may have left an event loop running on the main thread, where asyncio.run refuses."""
    with concurrent.futures.ThreadPoolExecutor(max_workers=1) as pool:
        return pool.submit(asyncio.run, coro).result()


class _Socket:
    """A viewer's WebSocket whose sends complete at once (no suspension), as a local socket's do."""

    def __init__(self, on_send: Callable[[str], None]) -> None:
        self.texts: list[str] = []
        self.closed: tuple[int, str] | None = None
        self._on_send = on_send
        self._gone = asyncio.Event()

    async def send_text(self, data: str) -> None:
        self.texts.append(data)
        self._on_send(data)

    async def send_bytes(self, data: bytes) -> None:
        raise AssertionError("no frame is published here")

    async def close(self, code: int = 1000, reason: str = "") -> None:
        self.closed = (code, reason)
        self._gone.set()

    async def receive(self) -> dict[str, Any]:
        await self._gone.wait()
        return {"type": "websocket.disconnect"}


def test_a_grant_ending_as_a_send_completes_still_closes_the_socket() -> None:
    """Deterministic: the grant ends inside the hello's send, so the viewer cancels its sender
    after the send completed and before the sender resumed (on 3.11 the cancellation is lost)."""

    async def scenario() -> tuple[float, _Socket]:
        stream = SimpleNamespace(id="live", hello='{"type": "hello"}', broadcaster=Broadcaster())
        ended: asyncio.Future[tuple[int, str]] = asyncio.get_running_loop().create_future()

        def on_send(data: str) -> None:
            if data == stream.hello and not ended.done():
                ended.set_result((CLOSE_REVOKED, "the invite was revoked"))

        ws = _Socket(on_send)
        started = time.monotonic()
        viewer = asyncio.ensure_future(streams._run_viewer(
            cast(Any, ws), cast(LiveStream, stream), "msgpack", ended, "s1"))
        done, _ = await asyncio.wait({viewer}, timeout=5.0)
        took = time.monotonic() - started
        if not done:  # stuck: end it so the loop closes, and fail below
            viewer.cancel()
            await asyncio.wait({viewer}, timeout=5.0)
        return took, ws

    took, ws = run_async(scenario())
    assert took < WITHIN_S + SLACK_S, f"the viewer ran on for {took:.1f} s after its grant ended"
    assert [json.loads(t)["type"] for t in ws.texts] == ["hello", "end"]
    assert json.loads(ws.texts[-1])["reason"] == "the invite was revoked"
    assert ws.closed == (CLOSE_REVOKED, "the invite was revoked")


@pytest.fixture
def served(store: SqliteStore) -> Iterator[tuple[str, httpx.Client, Runtime]]:
    """The app under uvicorn (as conftest's ``server``), its runtime too, the re-check an hour away:
    only what happens at the revocation and the registration can end a socket here."""
    source = WorkerConfig(source=f"replay:{SQUAT}", table="soma_gemx", replay_speed=2.0, loop=True)
    app = create_app(settings=Settings(instance=instance()), store=store, source=source)
    rt: Runtime = app.state.runtime
    rt.grants.interval_s = 3600.0
    with running(app) as addr, httpx.Client(base_url=f"http://{addr}", timeout=30) as http:
        wait_ready(http)
        yield addr, http, rt


def _around_open(monkeypatch: pytest.MonkeyPatch, rt: Runtime, *, before: Callable[[], None] | None = None,
                 after: Callable[[], None] | None = None) -> None:
    """Run ``before``/``after`` once, on the loop, just before/after the next grant registers."""
    real_open = rt.grants.open
    calls = {"n": 0}

    def open_(*args: Any, **kwargs: Any) -> Grant:
        calls["n"] += 1
        first = calls["n"] == 1
        if first and before is not None:
            before()
        grant = real_open(*args, **kwargs)
        if first and after is not None:
            after()
        return grant

    monkeypatch.setattr(rt.grants, "open", open_)


def _ends_revoked(ws: Any) -> list[Any]:
    """Read until the close; what came, and the close is 1008 'revoked' within a second."""
    got: list[Any] = []
    started = time.monotonic()
    with pytest.raises(ConnectionClosed):
        while time.monotonic() - started < 10.0:
            got.append(ws.recv(timeout=10.0))
    # from the connect: the revocation came first
    assert time.monotonic() - started < WITHIN_S + SLACK_S
    assert ws.close_code == CLOSE_REVOKED and "revoked" in (ws.close_reason or ""), ws.close_reason
    return got


def _invite(http: httpx.Client, store: SqliteStore) -> tuple[str, str, str, str]:
    clinician = store.create_api_key(name="Dr R", role=Role.CLINICIAN)[1]
    sid = recording(http, clinician)
    made = http.post(f"/api/sessions/{sid}/invites", headers=bearer(clinician),
                     json={"ttl_s": 600, "scopes": ["stream"]})
    assert made.status_code == 201, made.text
    return clinician, sid, made.json()["token"], made.json()["invite_id"]


def _revoke(rt: Runtime, invite_id: str) -> Callable[[], None]:
    """What the revoke route does (service/server/admin.py), run at a chosen moment."""
    def revoke() -> None:
        rt.store.revoke_invite(invite_id)
        rt.grants.revoke_invite(invite_id)
    return revoke


@pytest.mark.parametrize("when", ["before", "after"])
def test_an_invite_revoked_around_the_registration_ends_its_socket_at_once(
        served: tuple[str, httpx.Client, Runtime], store: SqliteStore,
        monkeypatch: pytest.MonkeyPatch, when: str) -> None:
    """Revoked after the handshake's check, just before (the route finds no grant) or just after
    (before the accept) the grant registers: an ``end`` message and 1008, no frame, no hello."""
    addr, http, rt = served
    clinician, sid, token, invite_id = _invite(http, store)
    _around_open(monkeypatch, rt, **{when: _revoke(rt, invite_id)})
    try:
        with connect(f"ws://{addr}/ws/sessions/{sid}?invite={token}") as ws:
            got = _ends_revoked(ws)
        assert all(isinstance(m, str) for m in got), "a frame was sent after the revocation"
        kinds = [json.loads(m)["type"] for m in got]
        assert kinds[-1:] == ["end"] and "hello" not in kinds, kinds
    finally:
        http.post(f"/api/sessions/{sid}/stop", headers=bearer(clinician))


def test_a_key_revoked_just_before_the_registration_ends_its_socket_at_once(
        served: tuple[str, httpx.Client, Runtime], store: SqliteStore,
        monkeypatch: pytest.MonkeyPatch) -> None:
    addr, _, rt = served
    record, key = store.create_api_key(name="Dr S", role=Role.CLINICIAN)

    def revoke() -> None:  # what DELETE /api/keys/{id} does
        rt.store.revoke_api_key(record.id)
        rt.key_gate.invalidate(record.id)
        rt.grants.revoke_key(record.id)

    _around_open(monkeypatch, rt, before=revoke)
    with connect(f"ws://{addr}/ws/live", additional_headers=bearer(key)) as ws:
        got = _ends_revoked(ws)
    assert all(isinstance(m, str) for m in got) and json.loads(got[-1])["type"] == "end"


def test_recheck_finds_a_revocation_that_came_before_the_registration(store: SqliteStore) -> None:
    """Grants.recheck in the store alone: the invite's revocation, the key's, else nothing."""
    session = store.create_session(subject="P14", consent=CONSENT, provenance={})
    invite = store.create_invite(session.id, ttl_s=60, scopes=frozenset({InviteScope.STREAM}))[0]
    key = store.create_api_key(name="Dr T", role=Role.CLINICIAN)[0]
    grants = Grants()

    async def registered(actor: str) -> Grant:
        return grants.open(actor, lambda code, reason: None, session_id=session.id, kind="ingest")

    by_invite = run_async(registered(f"invite:{invite.id}"))
    by_key = run_async(registered(f"key:{key.id}"))
    assert grants.recheck(by_invite, store, {}) is None and grants.recheck(by_key, store, {}) is None
    store.revoke_invite(invite.id)
    store.revoke_api_key(key.id)
    assert grants.recheck(by_invite, store, {}) == (CLOSE_REVOKED, "the invite was revoked")
    assert grants.recheck(by_key, store, {}) == (CLOSE_REVOKED, "the API key was revoked")
