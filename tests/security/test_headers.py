"""One public address and the headers, against a real uvicorn on loopback (issue 12, "One public
address" and "Headers"; finding 10's foreign ``Host``, cross-site ``--no-auth`` POST and ``/docs``).

- only loopback's names and the public URL's are served as ``Host`` (DNS rebinding sends its own
  name and gets 400), HTTP and WebSocket alike;
- binding beyond loopback needs ``--public-url`` (a ``SettingsError`` naming it at start);
- ``/docs`` is Swagger UI from the app's own copy (no external URL) under a Content-Security-Policy;
- without keys, a browser's state-changing request from another site is refused (403); the pages'
  header ``X-Jointangles-Client``, a same-origin ``Origin`` or a client that is no browser pass.

Each test failed on the code before ``service/server/guards.py`` and ``--public-url`` (a foreign
Host was served, 0.0.0.0 started without a public URL, /docs loaded Swagger UI from a CDN with no
CSP, a cross-site form started a recording).
"""

from __future__ import annotations

import base64
import hashlib
import os
import re
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from service.capture.supervisor import WorkerConfig
from service.server.app import create_app
from service.server.pages import vendor_missing
from service.server.settings import Settings, SettingsError, settings_from
from service.store import SqliteStore
from tests.service.serving import CONSENT, free_port, instance, running

ROOT = Path(__file__).resolve().parents[2]
SQUAT = ROOT / "examples" / "squat_soma.npz"
PUBLIC = "https://clinic.example"
PAGES = {"X-Jointangles-Client": "pages"}  # what service/server/ui/static/js/api.js sends
FORM = {"Content-Type": "application/x-www-form-urlencoded"}


@pytest.fixture(scope="module")
def addr(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """The service without keys on a loopback port, its public URL https://clinic.example (as
    behind deploy/nginx-jointangles.conf)."""
    store = SqliteStore(tmp_path_factory.mktemp("data"))
    port = free_port()
    settings = Settings(no_auth=True, port=port, public_url=PUBLIC, instance=instance())
    source = WorkerConfig(source=f"replay:{SQUAT}", table="soma_gemx", loop=True)
    app = create_app(settings=settings, store=store, source=source)
    try:
        with running(app, port=port) as a:
            yield a
    finally:
        store.close()


def client(addr: str) -> httpx.Client:
    return httpx.Client(base_url=f"http://{addr}", timeout=30)


@pytest.mark.parametrize("host", ["evil.example", "evil.example:{port}", "clinic.example.evil.example",
                                  "10.0.0.5:{port}", "0.0.0.0:{port}"])
def test_a_foreign_host_header_is_refused(addr: str, host: str) -> None:
    port = addr.rsplit(":", 1)[1]
    with client(addr) as http:
        for path in ("/health", "/api/whoami", "/api/sessions", "/live"):
            answer = http.get(path, headers={"Host": host.format(port=port)})
            assert answer.status_code == 400, (path, answer.status_code)
            assert "Invalid host header" in answer.text


def test_a_foreign_host_cannot_open_a_websocket(addr: str) -> None:
    host, port = addr.rsplit(":", 1)
    for name, refused in ((f"evil.example:{port}", True), (addr, False)):
        with socket.create_connection((host, int(port)), timeout=10) as s:
            s.sendall((f"GET /ws/live HTTP/1.1\r\nHost: {name}\r\nUpgrade: websocket\r\n"
                       "Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
                       "Sec-WebSocket-Version: 13\r\n\r\n").encode())
            status = s.recv(4096).split(b"\r\n", 1)[0].decode()
        assert (" 400 " in status) if refused else (" 101 " in status), (name, status)


@pytest.mark.parametrize("host", ["127.0.0.1:{port}", "localhost:{port}", "[::1]:{port}", "LOCALHOST:{port}",
                                  "127.0.0.1", "clinic.example", "Clinic.Example:443"])
def test_loopback_and_the_public_url_are_served(addr: str, host: str) -> None:
    port = addr.rsplit(":", 1)[1]
    with client(addr) as http:
        assert http.get("/health", headers={"Host": host.format(port=port)}).status_code == 200


def test_binding_beyond_loopback_needs_a_public_url(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith("JOINTANGLES_")}
    cmd = [sys.executable, "-m", "service", "serve", "--host", "0.0.0.0", "--port", str(free_port()),
           "--source", "demo", "--data-dir", str(tmp_path)]
    refused = subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert refused.returncode == 2, refused.stderr
    assert "public_url" in refused.stderr and "JOINTANGLES_PUBLIC_URL" in refused.stderr
    assert not (tmp_path / "jointangles.db").exists() and not list(tmp_path.iterdir()), "nothing started"
    checked = subprocess.run([*cmd, "--public-url", PUBLIC, "--check-config"], env=env, cwd=ROOT,
                             capture_output=True, text=True, timeout=120)
    assert checked.returncode == 0, checked.stderr
    assert f"public_url = {PUBLIC}" in checked.stdout
    with pytest.raises(SettingsError, match=r"public_url: required with host '0\.0\.0\.0'"):
        settings_from(None, env={"JOINTANGLES_HOST": "0.0.0.0"})
    s = settings_from(None, env={"JOINTANGLES_HOST": "0.0.0.0", "JOINTANGLES_PUBLIC_URL": PUBLIC + "/",
                                 "JOINTANGLES_ALLOWED_ORIGINS": "https://kiosk.example:8443"})
    assert s.public_url == PUBLIC and s.allowed_hosts == ("127.0.0.1", "[::1]", "clinic.example",
                                                          "kiosk.example", "localhost")
    assert set(s.origins) == {PUBLIC, "https://kiosk.example:8443", "http://127.0.0.1:8000",
                              "http://localhost:8000", "http://[::1]:8000"}
    for bad in ("clinic.example", "https://clinic.example/app", "ftp://clinic.example",
                "https://user:secret@clinic.example"):
        with pytest.raises(SettingsError, match="public_url: expected an origin") as err:
            Settings(public_url=bad)
        assert "secret" not in str(err.value)


def test_docs_are_served_from_the_app_under_a_policy(addr: str) -> None:
    if vendor_missing():
        pytest.skip(f"browser libraries not installed ({vendor_missing()}); scripts/setup installs them")
    with client(addr) as http:
        docs = http.get("/docs")
        assert docs.status_code == 200
        assert not re.search(r"(https?:)?//[a-z]", docs.text, flags=re.I), "no URL outside the app"
        policy = docs.headers["content-security-policy"]
        assert "default-src 'self'" in policy and "frame-ancestors 'none'" in policy
        for inline in re.findall(r"<script>(.*?)</script>", docs.text, flags=re.S):  # allowed by its hash
            digest = base64.b64encode(hashlib.sha256(inline.encode()).digest()).decode()
            assert f"'sha256-{digest}'" in policy
        for src in re.findall(r'(?:src|href)="([^"]+)"', docs.text):
            assert src.startswith("/vendor/swagger-ui-dist/")
            got = http.get(src)
            assert got.status_code == 200 and got.headers["content-security-policy"], src
        assert http.get("/redoc").status_code == 404, "ReDoc (from a CDN) is off"
        assert http.get("/openapi.json").json()["info"]["title"] == "jointangles"


def _session(http: httpx.Client) -> str:
    made = http.post("/api/sessions", json={"subject": "P7", "exercise": "squats", "consent": CONSENT},
                     headers=PAGES)
    assert made.status_code == 201, made.text
    return str(made.json()["id"])


@pytest.mark.parametrize("headers", [
    {"Origin": "https://evil.example", **FORM},  # a cross-site <form method=post>
    {"Origin": "null", **FORM},  # the same from a sandboxed frame or with no-referrer
    {"Origin": "https://evil.example", "Content-Type": "text/plain"},  # fetch(..., {mode: "no-cors"})
    {"Sec-Fetch-Site": "cross-site", **FORM},
    {"Origin": "http://127.0.0.1:1", **FORM},  # loopback on another port is another origin
    FORM,  # a browser too old to send Origin
    {"Content-Type": "text/plain"},
])
def test_without_keys_a_cross_site_post_is_refused(addr: str, headers: dict[str, str]) -> None:
    with client(addr) as http:
        sid = _session(http)
        refused = http.post(f"/api/sessions/{sid}/start", headers=headers, content=b"a=1")
        assert refused.status_code == 403 and "X-Jointangles-Client" in refused.json()["detail"]
        assert http.get(f"/api/sessions/{sid}").json()["state"] == "created", "nothing changed"
        evil = {"Origin": "https://evil.example"}
        assert http.delete(f"/api/sessions/{sid}", headers=evil).status_code == 403
        assert http.post("/api/tickets", json={"path": "/ws/live"},
                         headers={"Origin": "https://evil.example"}).status_code == 403


@pytest.mark.parametrize("headers", [
    PAGES,  # the pages' header (api.js), whatever the Origin
    {**PAGES, "Origin": "https://evil.example", **FORM},
    {"Origin": "http://127.0.0.1:{port}"},  # a same-origin Origin
    {"Origin": PUBLIC},
    {"Sec-Fetch-Site": "same-origin"},
    {},  # a client that is no browser (CLI, tests): no Origin, no form body
])
def test_without_keys_the_pages_and_other_clients_still_act(addr: str, headers: dict[str, str]) -> None:
    port = addr.rsplit(":", 1)[1]
    with client(addr) as http:
        sid = _session(http)
        sent = {k: v.format(port=port) for k, v in headers.items()}
        started = http.post(f"/api/sessions/{sid}/start", headers=sent)
        assert started.status_code == 200 and started.json()["state"] == "recording", started.text
        assert http.post(f"/api/sessions/{sid}/stop", headers=PAGES).status_code == 200
        assert http.get("/api/whoami", headers={"Origin": "https://evil.example"}).status_code == 200, \
            "GET changes nothing (and CORS keeps its answer from another site)"
