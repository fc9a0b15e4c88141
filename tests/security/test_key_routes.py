"""Keys and invites over REST, against a real uvicorn: an admin creates, lists and revokes keys (the
secret in the create reply only), a revoked key's socket closes within a second and its REST calls
answer 401; clinicians and devices may not manage keys; a session's invites are listed and revoked
(a device gets 404 for a session it may not read) and a revoked invite's socket closes within a
second; the CLI and the routes see the same keys. Each failed before service/server/admin.py
(issue 12, "Keys and invites over REST": the routes did not exist).

Issue 14 item 8 (administration): ``GET /api/invites`` lists the links of every session in
progress for an admin only; and against ``python -m service serve`` itself, the start-up hint's
``keys create`` command reaches the server's own store from any working directory (it named no
``--data-dir``, so keys landed in ``./data``), and a start without a camera prints no OpenCV
warning (it printed two on every start). Each failed before.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import pytest
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from service.__main__ import main
from service.store import InviteScope, NotFoundError, Role, SqliteStore
from tests.security.test_socket_grants import bearer, closed_after, recording
from tests.service.serving import CONSENT, free_port, instance, wait_for

ROOT = Path(__file__).resolve().parents[2]
SQUAT = ROOT / "examples" / "squat_soma.npz"
WITHIN_S = 1.0  # a revoked key's or invite's open socket is closed within a second


@pytest.fixture
def admin(store: SqliteStore) -> tuple[str, str]:
    """An admin key made in the store: its id and the key."""
    record, key = store.create_api_key(name="ops", role=Role.ADMIN)
    return record.id, key


def test_an_admin_creates_a_key_that_works_and_is_listed_without_its_secret(
        server: tuple[str, httpx.Client], admin: tuple[str, str]) -> None:
    _, http = server
    admin_id, admin_key = admin
    made = http.post("/api/keys", headers=bearer(admin_key), json={"name": "Dr E", "role": "clinician"})
    assert made.status_code == 201, made.text
    body = made.json()
    key, key_id = body["key"], body["id"]
    assert key.startswith(f"jak_{key_id}_") and body["role"] == "clinician" and body["active"] is True
    assert http.get("/api/streams", headers=bearer(key)).status_code == 200  # the new key works
    listed = http.get("/api/keys", headers=bearer(admin_key))
    assert listed.status_code == 200, listed.text
    rows = {row["id"]: row for row in listed.json()}
    assert rows[key_id]["name"] == "Dr E" and rows[key_id]["active"] is True and admin_id in rows
    secret = key.split("_", 2)[2]
    assert secret not in listed.text and all(set(r) == set(rows[key_id]) for r in rows.values())
    assert not {"key", "hash", "salt", "secret", "kdf"} & set(rows[key_id])
    audit = http.get("/api/audit", headers=bearer(admin_key)).json()
    created = [e for e in audit["items"] if e["action"] == "create_key"]
    assert created and created[0]["actor"] == f"key:{admin_id}" and created[0]["detail"]["key"] == key_id
    assert secret not in json.dumps(audit)


def test_a_key_revoked_over_rest_closes_its_socket_within_a_second_and_answers_401(
        server: tuple[str, httpx.Client], admin: tuple[str, str]) -> None:
    addr, http = server
    admin_id, admin_key = admin
    made = http.post("/api/keys", headers=bearer(admin_key), json={"name": "Dr F", "role": "clinician"})
    key, key_id = made.json()["key"], made.json()["id"]
    other = http.post("/api/keys", headers=bearer(admin_key), json={"name": "Dr G", "role": "clinician"})
    assert http.get("/api/streams", headers=bearer(key)).status_code == 200  # now in the verified-key cache
    with connect(f"ws://{addr}/ws/live", additional_headers=bearer(key)) as live, \
            connect(f"ws://{addr}/ws/live", additional_headers=bearer(other.json()["key"])) as bystander:
        for ws in (live, bystander):
            assert json.loads(ws.recv(timeout=30))["type"] == "hello"
        revoked = http.delete(f"/api/keys/{key_id}", headers=bearer(admin_key))
        at_revoke = time.monotonic()
        assert revoked.status_code == 200, revoked.text
        assert revoked.json()["active"] is False and revoked.json()["revoked_at"] is not None
        assert "key" not in revoked.json()
        at, _ = closed_after(live, 5.0)
        assert at - at_revoke < WITHIN_S
        assert live.close_code == 1008 and "revoked" in (live.close_reason or ""), live.close_reason
        bystander.recv(timeout=5)  # another key's socket goes on
    assert http.get("/api/streams", headers=bearer(key)).status_code == 401
    with pytest.raises(InvalidStatus):  # the handshake is refused too
        connect(f"ws://{addr}/ws/live", additional_headers=bearer(key)).close()
    again = http.delete(f"/api/keys/{key_id}", headers=bearer(admin_key))  # idempotent
    assert again.status_code == 200 and again.json()["revoked_at"] == revoked.json()["revoked_at"]
    assert http.delete("/api/keys/0123456789ab", headers=bearer(admin_key)).status_code == 404
    assert http.delete("/api/keys/not-an-id", headers=bearer(admin_key)).status_code == 422
    audit = http.get("/api/audit", headers=bearer(admin_key)).json()["items"]
    gone = [e for e in audit if e["action"] == "revoke_key" and e["detail"]["key"] == key_id]
    assert gone and gone[-1]["actor"] == f"key:{admin_id}" and gone[-1]["detail"]["sockets_closed"] == 1


def test_clinicians_and_devices_may_not_manage_keys(server: tuple[str, httpx.Client], store: SqliteStore,
                                                     admin: tuple[str, str]) -> None:
    _, http = server
    admin_id, _ = admin
    for role in (Role.CLINICIAN, Role.DEVICE):
        key = store.create_api_key(name=f"not admin {role.value}", role=role)[1]
        assert http.get("/api/keys", headers=bearer(key)).status_code == 403
        made = http.post("/api/keys", headers=bearer(key), json={"name": "mine", "role": "admin"})
        assert made.status_code == 403
        assert http.delete(f"/api/keys/{admin_id}", headers=bearer(key)).status_code == 403
    assert http.get("/api/keys").status_code == 401
    assert http.post("/api/keys", json={"name": "x", "role": "admin"}).status_code == 401
    assert all(k.active for k in store.list_api_keys())
    assert len(store.list_api_keys()) == 3  # admin, clinician, device: none made


def test_an_invite_is_listed_and_revoked_and_its_socket_closes_within_a_second(
        server: tuple[str, httpx.Client], store: SqliteStore, admin: tuple[str, str]) -> None:
    addr, http = server
    clinician = store.create_api_key(name="Dr H", role=Role.CLINICIAN)[1]
    sid = recording(http, clinician)
    made = http.post(f"/api/sessions/{sid}/invites", headers=bearer(clinician),
                     json={"ttl_s": 600, "scopes": ["stream"]})
    assert made.status_code == 201, made.text
    token, invite_id = made.json()["token"], made.json()["invite_id"]
    try:
        listed = http.get(f"/api/sessions/{sid}/invites", headers=bearer(clinician))
        assert listed.status_code == 200, listed.text
        assert [(i["invite_id"], i["state"], i["scopes"]) for i in listed.json()] == [(invite_id, "active",
                                                                                       ["stream"])]
        assert token.split("_", 2)[2] not in listed.text and "token" not in listed.json()[0]
        with connect(f"ws://{addr}/ws/sessions/{sid}?invite={token}") as ws:
            assert json.loads(ws.recv(timeout=30))["type"] == "hello"
            revoked = http.delete(f"/api/sessions/{sid}/invites/{invite_id}", headers=bearer(clinician))
            at_revoke = time.monotonic()
            assert revoked.status_code == 200, revoked.text
            assert revoked.json()["state"] == "revoked" and revoked.json()["revoked_at"] is not None
            at, _ = closed_after(ws, 5.0)
            assert at - at_revoke < WITHIN_S
            assert ws.close_code == 1008 and "revoked" in (ws.close_reason or ""), ws.close_reason
        after = http.get(f"/api/sessions/{sid}/invites", headers=bearer(clinician)).json()
        assert after[0]["state"] == "revoked"
        with pytest.raises(InvalidStatus):  # the link is dead
            connect(f"ws://{addr}/ws/sessions/{sid}?invite={token}").close()
        audit = http.get("/api/audit", headers=bearer(admin[1]), params={"session_id": sid}).json()["items"]
        assert {"list_invites", "revoke_invite"} <= {e["action"] for e in audit}
        assert token.split("_", 2)[2] not in json.dumps(audit)
    finally:
        http.post(f"/api/sessions/{sid}/stop", headers=bearer(clinician))


def test_invites_follow_the_ownership_rule(server: tuple[str, httpx.Client], store: SqliteStore,
                                           admin: tuple[str, str]) -> None:
    """A device gets 404 for a session it may not read and 403 for its own; an invite is revoked
    only through its own session."""
    _, http = server
    clinician = store.create_api_key(name="Dr I", role=Role.CLINICIAN)[1]
    kiosk = store.create_api_key(name="kiosk 3", role=Role.DEVICE)[1]
    theirs = http.post("/api/sessions", headers=bearer(clinician),
                       json={"subject": "P10", "exercise": "squats", "consent": CONSENT}).json()["id"]
    other = http.post("/api/sessions", headers=bearer(clinician),
                      json={"subject": "P11", "exercise": "squats", "consent": CONSENT}).json()["id"]
    own = http.post("/api/sessions", headers=bearer(kiosk),
                    json={"subject": "P12", "exercise": "squats", "consent": CONSENT}).json()["id"]
    invite_id = http.post(f"/api/sessions/{theirs}/invites", headers=bearer(clinician),
                          json={"scopes": ["stream"]}).json()["invite_id"]
    assert http.get(f"/api/sessions/{theirs}/invites", headers=bearer(kiosk)).status_code == 404
    assert http.delete(f"/api/sessions/{theirs}/invites/{invite_id}",
                       headers=bearer(kiosk)).status_code == 404
    assert http.get(f"/api/sessions/{own}/invites", headers=bearer(kiosk)).status_code == 403
    assert http.get("/api/sessions/nope/invites", headers=bearer(clinician)).status_code == 404
    assert http.get(f"/api/sessions/{theirs}/invites").status_code == 401
    # through another session's path: not found, and the invite stays valid
    assert http.delete(f"/api/sessions/{other}/invites/{invite_id}",
                       headers=bearer(clinician)).status_code == 404
    kept = http.get(f"/api/sessions/{theirs}/invites", headers=bearer(admin[1])).json()
    assert kept[0]["state"] == "active"
    assert http.get(f"/api/sessions/{other}/invites", headers=bearer(admin[1])).json() == []


def test_the_cli_and_the_routes_share_the_store(server: tuple[str, httpx.Client], store: SqliteStore,
                                                admin: tuple[str, str], tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    _, http = server
    data = str(tmp_path / "data")
    made = http.post("/api/keys", headers=bearer(admin[1]), json={"name": "kiosk 4", "role": "device"}).json()
    assert main(["keys", "list", "--data-dir", data]) == 0
    assert f"{made['id']}\tdevice\tactive\tkiosk 4" in capsys.readouterr().out
    assert main(["keys", "create", "--role", "clinician", "--name", "Dr J", "--data-dir", data]) == 0
    cli_key = capsys.readouterr().out.strip().splitlines()[-1]
    rows = {r["id"]: r for r in http.get("/api/keys", headers=bearer(admin[1])).json()}
    cli_id = cli_key.split("_")[1]
    assert rows[cli_id]["name"] == "Dr J" and rows[cli_id]["role"] == "clinician"
    assert http.delete(f"/api/keys/{cli_id}", headers=bearer(admin[1])).status_code == 200
    assert main(["keys", "list", "--data-dir", data]) == 0
    assert f"{cli_id}\tclinician\trevoked\tDr J" in capsys.readouterr().out


def test_list_invites_in_the_store(store: SqliteStore) -> None:
    """The store method the routes and the grants' re-check use: records only, oldest first."""
    with pytest.raises(NotFoundError):
        store.list_invites("nope")
    session = store.create_session(subject="P13", consent=CONSENT, provenance={})
    assert store.list_invites(session.id) == []
    first = store.create_invite(session.id, ttl_s=60, scopes=frozenset({InviteScope.STREAM}))[0]
    second = store.create_invite(session.id, ttl_s=60, scopes=frozenset(InviteScope))[0]
    store.revoke_invite(first.id)
    listed = store.list_invites(session.id)
    assert [i.id for i in listed] == [first.id, second.id]
    assert listed[0].revoked_at is not None and listed[1].revoked_at is None
    assert listed[1].scopes == frozenset(InviteScope)


def test_an_admin_lists_the_links_of_sessions_in_progress(server: tuple[str, httpx.Client],
                                                          store: SqliteStore, admin: tuple[str, str]) -> None:
    """Open sessions' invites with their pseudonym, never a token; an ended session's are not
    listed (they open nothing); admin only; audited."""
    _, http = server
    clinician = store.create_api_key(name="Dr K", role=Role.CLINICIAN)[1]
    kiosk = store.create_api_key(name="kiosk 5", role=Role.DEVICE)[1]
    open_sid = http.post("/api/sessions", headers=bearer(clinician),
                         json={"subject": "P20", "exercise": "squats", "consent": CONSENT}).json()["id"]
    ended_sid = recording(http, clinician)
    stream_only = {"scopes": ["stream"]}
    made = http.post(f"/api/sessions/{open_sid}/invites", headers=bearer(clinician), json=stream_only)
    token, invite_id = made.json()["token"], made.json()["invite_id"]
    http.post(f"/api/sessions/{ended_sid}/invites", headers=bearer(clinician), json=stream_only)
    assert http.post(f"/api/sessions/{ended_sid}/stop", headers=bearer(clinician)).status_code == 200
    for key in (clinician, kiosk):
        assert http.get("/api/invites", headers=bearer(key)).status_code == 403
    assert http.get("/api/invites").status_code == 401
    listed = http.get("/api/invites", headers=bearer(admin[1]))
    assert listed.status_code == 200, listed.text
    rows = listed.json()
    fields = ("invite_id", "session_id", "subject", "state", "session_state")
    assert [tuple(r[f] for f in fields) for r in rows] == [(invite_id, open_sid, "P20", "active", "created")]
    assert token.split("_", 2)[2] not in listed.text and "token" not in rows[0]
    audit = http.get("/api/audit", headers=bearer(admin[1]), params={"limit": 5}).json()["items"]
    assert audit[0]["action"] == "list_all_invites" and audit[0]["actor"] == f"key:{admin[0]}"
    assert audit[0]["detail"]["count"] == 1


# -- against `python -m service serve` ------------------------------------------------------------


@dataclass
class Started:
    """A ``python -m service serve --source auto`` child, its output so far, split by stream."""

    base: str
    data_dir: Path
    proc: subprocess.Popen[str]
    out: list[str] = field(default_factory=list)
    err: list[str] = field(default_factory=list)

    def stdout(self) -> str:
        return "".join(self.out)

    def stderr(self) -> str:
        return "".join(self.err)


def _env_without_settings() -> dict[str, str]:
    """This process's environment less any ``JOINTANGLES_*`` setting (a data directory, say)."""
    return {k: v for k, v in os.environ.items() if not k.startswith("JOINTANGLES_")}


@pytest.fixture(scope="module")
def started(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Started]:
    """The real service on a fresh data directory (a space in its path: the hint must quote it)."""
    data_dir = tmp_path_factory.mktemp("hint") / "clinic data"
    port = free_port()
    env = _env_without_settings() | {"PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "service", "serve", "--source", "auto", "--port", str(port),
         "--data-dir", str(data_dir), "--instance", instance()],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    srv = Started(f"http://127.0.0.1:{port}", data_dir, proc)
    assert proc.stdout is not None and proc.stderr is not None
    readers = [threading.Thread(target=lambda f=f, into=into: into.extend(iter(f.readline, "")), daemon=True)
               for f, into in ((proc.stdout, srv.out), (proc.stderr, srv.err))]
    for r in readers:
        r.start()

    def up() -> bool:
        try:
            return httpx.get(f"{srv.base}/health", timeout=2).status_code == 200
        except httpx.TransportError:
            assert proc.poll() is None, f"the server exited early:\n{srv.stdout()}{srv.stderr()}"
            return False

    try:
        wait_for(up, 120, "the server to answer /health", poll_s=0.2)
        yield srv
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(30)
        for r in readers:
            r.join(5)
        proc.stdout.close()
        proc.stderr.close()


def test_the_start_up_hint_makes_keys_in_the_servers_own_store(started: Started, tmp_path: Path) -> None:
    """Its command, run as printed from another directory, makes a key the running server takes."""
    lines = [line for line in started.stdout().splitlines() if " keys create " in line]
    assert len(lines) == 1, started.stdout()
    words = shlex.split(lines[0])
    assert words[words.index("--data-dir") + 1] == str(started.data_dir.resolve()), lines[0]
    assert words[:3] == ["python", "-m", "service"] and "NAME" in words
    command = [sys.executable, *words[1:]]
    command[command.index("NAME")] = "Dr Hint"
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = _env_without_settings()
    env["PYTHONPATH"] = str(ROOT)
    made = subprocess.run(command, cwd=elsewhere, env=env, capture_output=True, text=True, timeout=120)
    assert made.returncode == 0, made.stderr
    key = made.stdout.strip().splitlines()[-1]
    who = httpx.get(f"{started.base}/api/whoami", headers=bearer(key), timeout=10)
    assert who.status_code == 200 and who.json()["role"] == "clinician", who.text
    assert not (elsewhere / "data").exists()  # nothing made in the working directory's ./data
    assert f"http://127.0.0.1:{started.base.rsplit(':', 1)[1]}/admin" in started.stdout()


OPENCV_LOG = re.compile(r"\[ *(WARN|ERROR|INFO):|VIDEOIO|cap_v4l|cap_ffmpeg")


@pytest.mark.skipif(Path("/dev/video0").exists(), reason="a camera is attached: `auto` opens it")
def test_a_start_without_a_camera_prints_no_opencv_warning(started: Started) -> None:
    """``--source auto`` probes camera 0: no OpenCV log line, one line of ours saying what happened."""
    wait_for(lambda: " keys create " in started.stdout(), 10, "the start-up output")
    assert not OPENCV_LOG.search(started.stderr()), started.stderr()
    ours = [line for line in started.stdout().splitlines() if line.startswith("no local camera")]
    expected = "no local camera (camera 0: no such device (/dev/video0)): serving the bundled demo clip"
    assert ours == [expected], started.stdout()


def test_a_camera_that_is_not_one_is_refused_without_an_opencv_warning() -> None:
    """``/dev/null`` exists but captures nothing: OpenCV's V4L2 backend warns about it unless the
    probe silences it (as it does for any real device node that cannot capture)."""
    probe = ("from service.capture.sources import probe_camera, CameraSource; "
             "print(probe_camera('/dev/null')); s = CameraSource('/dev/null'); print(s.read(timeout=0.5)); "
             "print(s.health().last_error); s.close()")
    done = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    why = "busy, not a capture device, or no permission"
    assert done.stdout.splitlines() == [why, "None", f"cannot open camera /dev/null: {why}"]
    assert not OPENCV_LOG.search(done.stderr), done.stderr
