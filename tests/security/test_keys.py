"""API-key verification off the event loop, with a cache and a limit on failed attempts (issue 12,
finding 6), against a real uvicorn on loopback and a real SQLite store.

The flood: 30 WebSocket handshakes within one second from one address (127.0.0.2), each with a
known key id and a wrong secret. The server's threads are pinned to one core and this process's
clients to another (where the machine has two), as a one-core server would run: the viewer's
frames must keep coming, a valid key must still get in, and most wrong secrets must be refused
without running scrypt at all.
"""

from __future__ import annotations

import itertools
import json
import os
import socket
import threading
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Any

import httpx
from websockets.exceptions import InvalidStatus
from websockets.sync.client import ClientConnection, connect

from service.capture.worker import WorkerConfig
from service.server.access import Role as AccessRole
from service.server.app import create_app
from service.server.keycache import KeyGate
from service.server.runtime import Runtime, StoreKeys
from service.server.settings import Settings
from service.store import Role, SqliteStore
from tests.service.serving import bearer, instance, running, wait_for, wait_ready

ROOT = Path(__file__).resolve().parents[2]
SQUAT = ROOT / "examples" / "squat_soma.npz"
FLOOD = 30  # wrong-secret handshakes, spread over FLOOD_S
FLOOD_S = 1.0
#: the property tested: viewers keep getting frames during the flood (the finding was a 1.27 s stall of
#: every viewer); the 100 ms target is a figure of bench/security.py, not an assertion here
MAX_GAP_S = 1.0
ATTACKER, OTHER = "127.0.0.2", "127.0.0.3"  # loopback source addresses (Linux routes all of 127/8)


class CountingKeys(StoreKeys):
    """Test double of the store's key verifier: the store's own check, counting each scrypt run."""

    def __init__(self, store: SqliteStore) -> None:
        super().__init__(store)
        self.runs = 0
        self._lock = threading.Lock()

    def verify_key(self, key: str) -> AccessRole | None:
        with self._lock:
            self.runs += 1
        return super().verify_key(key)


def wrong_secret(key: str) -> str:
    """The same key id with another secret of the same length."""
    prefix, ident, secret = key.split("_", 2)
    return f"{prefix}_{ident}_{'A' * len(secret) if secret[0] != 'A' else 'B' * len(secret)}"


@contextmanager
def open_ws(addr: str, key: str, *, source: str = "127.0.0.1",
            timeout: float = 20.0) -> Iterator[ClientConnection]:
    """A JSON viewer of /ws/live with ``key``, from the loopback address ``source``."""
    host, port = addr.rsplit(":", 1)
    sock = socket.create_connection((host, int(port)), timeout=timeout, source_address=(source, 0))
    try:
        with connect(f"ws://{addr}/ws/live?format=json", sock=sock, additional_headers=bearer(key),
                     open_timeout=timeout) as ws:
            yield ws
    finally:
        sock.close()


def refused(addr: str, key: str, *, source: str = "127.0.0.1") -> bool:
    """Whether a handshake with ``key`` is refused (HTTP 403: closed before accept)."""
    try:
        with open_ws(addr, key, source=source):
            return False
    except InvalidStatus as exc:
        assert exc.response.status_code == 403, exc.response.status_code
        return True


@contextmanager
def pinned_server(store: SqliteStore, keys: StoreKeys | None = None) -> Iterator[tuple[str, Runtime]]:
    """The app on loopback; its threads (and threads they start) on one core, this thread on another."""
    app = create_app(settings=Settings(instance=instance()), store=store, keys=keys,
                     source=WorkerConfig(source=f"replay:{SQUAT}", table="soma_gemx", replay_speed=1.0,
                                         loop=True))
    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    main = threading.main_thread()
    with running(app) as addr:
        with httpx.Client(base_url=f"http://{addr}", timeout=30) as http:
            wait_ready(http)
        if len(cores) >= 2:
            for t in threading.enumerate():
                if t is not main and t.native_id is not None:
                    os.sched_setaffinity(t.native_id, {cores[0]})
            os.sched_setaffinity(0, {cores[1]})  # this (main) thread and the client threads it starts
        try:
            yield addr, app.state.runtime
        finally:
            if cores:
                os.sched_setaffinity(0, set(cores))


class Viewer:
    """A /ws/live viewer in its own thread: the arrival time of every frame."""

    def __init__(self, ws: ClientConnection) -> None:
        self.ws, self.arrivals = ws, list[float]()
        self.error: Exception | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        try:
            while True:
                if json.loads(self.ws.recv(timeout=30))["type"] == "frame":
                    self.arrivals.append(time.monotonic())
        except Exception as exc:  # closed at the end of the test, or a failure to report
            self.error = exc

    def largest_gap(self, start: float, end: float) -> float:
        inside = [t for t in self.arrivals if start <= t <= end]
        assert len(inside) >= 10, f"expected 30 frames/s between the marks, got {len(inside)} ({self.error})"
        return max(b - a for a, b in itertools.pairwise(inside))

    def close(self) -> None:
        self.ws.close()
        self.thread.join(10)


def flood(addr: str, key: str, results: list[Any]) -> threading.Thread:
    """FLOOD handshakes with ``key``'s id and a wrong secret from ATTACKER within FLOOD_S, in threads."""
    bad = wrong_secret(key)

    def one(i: int) -> None:
        time.sleep(i * FLOOD_S / FLOOD)
        try:
            results.append(refused(addr, bad, source=ATTACKER))
        except Exception as exc:  # recorded and asserted on
            results.append(exc)

    def run() -> None:
        workers = [threading.Thread(target=one, args=(i,), daemon=True) for i in range(FLOOD)]
        for w in workers:
            w.start()
        for w in workers:
            w.join(60)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread


def test_a_flood_of_wrong_secrets_does_not_stall_a_viewer(store: SqliteStore) -> None:
    viewer_key = store.create_api_key(name="screen", role=Role.CLINICIAN)[1]
    target = store.create_api_key(name="kiosk", role=Role.CLINICIAN)[1]
    with pinned_server(store) as (addr, _), ExitStack() as stack:
        viewer = Viewer(stack.enter_context(open_ws(addr, viewer_key)))
        wait_for(lambda: len(viewer.arrivals) >= 30 or viewer.error is not None, 30,
                 "the viewer's first second of frames")
        assert viewer.error is None, viewer.error
        results: list[Any] = []
        start = time.monotonic()
        flood(addr, target, results).join(60)
        end = time.monotonic()
        time.sleep(0.2)
        gap = viewer.largest_gap(start, end)
        viewer.close()
    assert results == [True] * FLOOD, results
    assert gap <= MAX_GAP_S, f"a viewer waited {gap * 1e3:.0f} ms for a frame during the flood"


def test_a_valid_key_connects_during_a_flood(store: SqliteStore) -> None:
    target = store.create_api_key(name="kiosk", role=Role.CLINICIAN)[1]
    with pinned_server(store) as (addr, _):
        results: list[Any] = []
        attack = flood(addr, target, results)
        wait_for(lambda: len(results) >= 5, 30, "the flood's first refusals")
        for source in (OTHER, ATTACKER):  # not cached yet from another address; then cached
            began = time.monotonic()
            with open_ws(addr, target, source=source) as ws:
                took = time.monotonic() - began
                assert json.loads(ws.recv(timeout=10))["type"] == "hello"
            assert took <= 1.0, f"the valid key from {source} took {took:.2f} s to connect during the flood"
        during = len(results) < FLOOD
        attack.join(60)
    assert during, "the flood ended before the valid key connected: the test proves nothing"
    assert results == [True] * FLOOD, results


def test_the_limiter_spends_scrypt_on_few_failures(store: SqliteStore) -> None:
    target = store.create_api_key(name="kiosk", role=Role.CLINICIAN)[1]
    keys = CountingKeys(store)
    with pinned_server(store, keys) as (addr, _):
        results: list[Any] = []
        flood(addr, target, results).join(60)
        assert results == [True] * FLOOD, results
        failed_runs = keys.runs
        # another address is not locked out by the attacker's failures
        assert not refused(addr, target, source=OTHER)
    assert failed_runs <= FLOOD // 3, f"scrypt ran {failed_runs} times for {FLOOD} wrong secrets"
    assert keys.runs == failed_runs + 1


def test_a_revoked_key_stops_working_after_invalidate(store: SqliteStore) -> None:
    record, key = store.create_api_key(name="kiosk", role=Role.CLINICIAN)
    keys = CountingKeys(store)
    with pinned_server(store, keys) as (addr, rt):
        assert not refused(addr, key) and not refused(addr, key)
        assert keys.runs == 1, f"a valid key is verified once and then cached, got {keys.runs} runs"
        store.revoke_api_key(record.id)
        rt.key_gate.invalidate(record.id)
        assert refused(addr, key)


def test_the_gate_refills_expires_and_never_locks_a_valid_key_out() -> None:
    """The gate's rules on a fake clock: the budget per (key id, address), its refill, the cache's TTL."""
    now = [0.0]
    calls: list[str] = []
    good = "jak_0123456789ab_" + "s" * 43

    def verify(key: str) -> str | None:
        calls.append(key)
        return "clinician" if key == good else None

    gate = KeyGate(verify, ttl_s=5.0, burst=3, refill_s=2.0, clock=lambda: now[0])
    try:
        bad = wrong_secret(good)
        assert [gate.check_blocking(bad, "a") for _ in range(10)] == [None] * 10
        assert len(calls) == 3 and gate.refused == 7, (len(calls), gate.refused)
        # the valid key from the exhausted address waits for a refill; from another address it gets in
        assert gate.check_blocking(good, "a") is None and len(calls) == 3
        assert gate.check_blocking(good, "b") == "clinician" and len(calls) == 4
        assert gate.check_blocking(good, "a") == "clinician" and len(calls) == 4  # cached: any address
        now[0] += 5.01  # past the TTL; the attacker's bucket has refilled 2.5 tokens
        assert gate.check_blocking(good, "a") == "clinician" and len(calls) == 5
        assert gate.check_blocking(good, "a") == "clinician" and len(calls) == 5  # and it cost no token
        assert gate.invalidate("0123456789ab") == 1 and gate.invalidate("0123456789ab") == 0
        assert gate.check_blocking(good, "a") == "clinician" and len(calls) == 6
    finally:
        gate.close()


def test_invite_checks_share_the_budget_without_the_cache() -> None:
    """``call_blocking`` (invites): wrong secrets spend the (invite id, address) budget; a valid one
    does not, and is checked every time (its answer depends on expiry and scope, not the token)."""
    runs: list[str] = []
    gate: KeyGate[str] = KeyGate(lambda key: None, burst=2, clock=lambda: 0.0)
    good, bad = "jai_0123456789ab_" + "g" * 43, "jai_0123456789ab_" + "b" * 43

    def check(token: str) -> str | None:
        runs.append(token)
        return "invite" if token == good else None

    try:
        assert [gate.call_blocking(bad, "a", lambda: check(bad)) for _ in range(5)] == [None] * 5
        assert runs == [bad, bad] and gate.refused == 3
        assert [gate.call_blocking(good, "b", lambda: check(good)) for _ in range(3)] == ["invite"] * 3
        assert runs.count(good) == 3
        # an API key with the same id from the same address has a budget of its own
        assert gate.check_blocking("jak_0123456789ab_" + "k" * 43, "a") is None and gate.scrypt_runs == 6
    finally:
        gate.close()
