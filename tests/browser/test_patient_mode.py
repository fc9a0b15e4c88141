"""A patient's link opens the patient's screen of /live (issue 14, item 3), in real Chromium against
the real app: the exercise's name and instruction, one big cue, the target band, the count and
"Finish", nothing of the clinician's; the invite travels in the URL's fragment (never in a request
line); a blocked camera, each way a link ends (expired, revoked, the session stopped by the
clinician, taken over by another device) and a lost connection that comes back are said in plain
words. Links come from the server (``InviteOut.link``, on ``--public-url`` or the request's address),
with a warning on the clinician's screen when that address is loopback.
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from typing import Any
from urllib.parse import parse_qs, urlsplit

import httpx

from service.store import Role
from tests.browser.conftest import SocketLog, artifact, guarded_page, launch, replay
from tests.browser.layout import font_px, layout_problems
from tests.browser.test_live_page import SQUAT
from tests.service.serving import free_port

LIVE = "window.live && window.live.streamState === 'live' && window.live.latest"
PATIENT_PARTS = ["#p-title", "#instruction", "#status", "#finish", "[data-testid=camera]", "#cue",
                 "#target-line", "[data-testid=reps]"]
CLINICIAN_CONTROLS = ["#source", "#exercise", "#targets-button", "#invite-button", "#reset-reps", "#rep-rom",
                      "header.bar nav", "#diag", "#cards", "#chart", "#targets", "#warning"]
SIZES = [(1280, 720), (1920, 1080), (390, 844)]


@dataclass(frozen=True)
class Invited:
    link: str
    session_id: str
    invite_id: str
    clinician: str  # the clinician's key
    body: dict[str, Any]


def invite(server: Any, *, ttl_s: float = 3600.0, exercise: str = "squat",
           targets: str = "knee_angle:70-100") -> Invited:
    """A clinician's session and invite over REST, and the patient's link as /live builds it (the
    server's ``link`` with the page's exercise and bands added to the fragment)."""
    _, key = server.store.create_api_key(name=f"physio{time.monotonic_ns()}", role=Role.CLINICIAN)
    with httpx.Client(base_url=server.base, headers={"Authorization": f"Bearer {key}"}) as http:
        session = http.post("/api/sessions", json={
            "subject": "P-home", "exercise": "Squats",
            "consent": {"given": True, "by": "physio A", "text": "telerehabilitation (tests)"}}).json()
        body = http.post(f"/api/sessions/{session['id']}/invites", json={"ttl_s": ttl_s}).json()
    return Invited(link=f"{body['link']}&exercise={exercise}&targets={targets}", session_id=session["id"],
                   invite_id=body["invite_id"], clinician=key, body=body)


def session_state(server: Any, invited: Invited) -> str:
    with httpx.Client(base_url=server.base, headers={"Authorization": f"Bearer {invited.clinician}"}) as http:
        state: str = http.get(f"/api/sessions/{invited.session_id}").json()["state"]
    return state


def wait_state(server: Any, invited: Invited, want: str, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while (state := session_state(server, invited)) != want:
        assert time.monotonic() < deadline, f"session {invited.session_id} is {state!r}, not {want!r}"
        time.sleep(0.2)


def ended_with(page: Any, words: str, timeout: float = 15000) -> str:
    """Wait until the page's message says ``words``; the message."""
    page.wait_for_function("(w) => document.querySelector('[data-testid=banner]').textContent.includes(w)",
                           arg=words, timeout=timeout)
    text: str = page.inner_text("[data-testid=banner]")
    return text


def test_the_invite_answer_carries_a_link_with_the_token_in_its_fragment(serve: Any) -> None:
    with serve(replay(SQUAT)) as server:
        invited = invite(server)
    link = urlsplit(invited.body["link"])
    assert (link.scheme, link.netloc, link.path, link.query) == ("http", server.base[7:], "/live", "")
    assert parse_qs(link.fragment) == {"session": [invited.session_id], "invite": [invited.body["token"]]}
    assert "loopback" in invited.body["link_warning"] and "--public-url" in invited.body["link_warning"]


def test_links_are_built_on_the_public_url_without_a_warning(serve: Any) -> None:
    with serve(replay(SQUAT), public_url="https://clinic.example") as server:
        body = invite(server).body
    assert body["link"].startswith("https://clinic.example/live#session=") and body["link_warning"] is None


def test_the_clinician_is_warned_that_a_loopback_link_reaches_no_patient(browser: Any, serve: Any) -> None:
    with serve(replay(SQUAT)) as server:
        _, clinician = server.store.create_api_key(name="physio", role=Role.CLINICIAN)
        with guarded_page(browser, "live-link-warning") as (page, _):
            page.goto(f"{server.base}/live?exercise=squat&targets=knee_angle:70-100")
            page.fill("#key-input", clinician)
            page.click("#key-dialog button")
            page.get_by_test_id("invite-button").click()
            page.get_by_test_id("invite-subject").fill("P-home")
            page.get_by_test_id("invite-by").fill("physio A")
            page.get_by_test_id("invite-consent").check()
            page.get_by_test_id("invite-create").click()
            page.wait_for_function("document.querySelector('[data-testid=invite-link]').value !== ''")
            link = page.input_value("[data-testid=invite-link]")
            warning = page.inner_text("[data-testid=invite-warning]")
            visible = page.is_visible("[data-testid=invite-warning]")
            page.screenshot(path=str(artifact("live-link-warning.png")))
    parts = urlsplit(link)
    assert parts.path == "/live" and not parts.query, link  # nothing of the link in a request line
    fragment = parse_qs(parts.fragment)
    assert set(fragment) == {"session", "invite", "exercise", "targets"}, fragment
    assert fragment["targets"] == ["knee_angle:70-100"] and fragment["exercise"] == ["squat"]
    assert visible and "127.0.0.1" in warning and "--public-url" in warning, warning


def test_a_patient_link_shows_only_the_patient_screen_at_every_size(camera_browser: Any, serve: Any) -> None:
    with serve(replay(SQUAT)) as server:
        invited = invite(server)
        with guarded_page(camera_browser, "patient-screen", viewport=SIZES[0],
                          permissions=["camera"]) as (page, _):
            requested: list[str] = []
            page.on("request", lambda r: requested.append(r.url))
            log = SocketLog()
            log.attach(page)
            page.goto(invited.link)
            page.wait_for_function(LIVE + " && window.live.latest.valid", timeout=60000)
            page.wait_for_timeout(500)
            found: dict[tuple[int, int], list[str]] = {}
            for size in SIZES:
                page.set_viewport_size({"width": size[0], "height": size[1]})
                page.wait_for_timeout(400)
                found[size] = layout_problems(page, PATIENT_PARTS)
                page.screenshot(path=str(artifact(f"live-patient-{size[0]}x{size[1]}.png")))
                if size == (1280, 720):
                    cue_px = font_px(page, "#cue")
            shown = {sel: page.is_visible(sel) for sel in CLINICIAN_CONTROLS}
            title, instruction = page.inner_text("#p-title"), page.inner_text("#instruction")
            target = page.inner_text("[data-testid=target-line]")
            cue = page.wait_for_function(  # "—" while nobody is in view: read it when a word is shown
                "(() => { const t = document.querySelector('[data-testid=cue]').textContent;"
                " return ['IN RANGE', 'BELOW TARGET', 'ABOVE TARGET'].includes(t) ? t : null; })()",
                timeout=20000).json_value()
            assert not page.is_visible("#key-dialog")  # the link is all a patient needs
    assert all(not p for p in found.values()), found
    assert not [sel for sel, visible in shown.items() if visible], shown
    assert title == "Squats" and "knees" in instruction, (title, instruction)
    assert "70–100" in target, target
    assert cue in ("IN RANGE", "BELOW TARGET", "ABOVE TARGET"), cue
    assert cue_px >= 48, cue_px
    # the token is in the fragment: no HTTP request line carries it, only the sockets' own
    assert not [u for u in requested if "invite=" in u and not u.startswith("ws")], requested
    assert [u for u in log.urls if "/ws/ingest?invite=" in u]


def test_a_blocked_camera_says_to_allow_it_in_the_address_bar(playwright_session: Any, serve: Any) -> None:
    blocked = launch(playwright_session, "--use-fake-device-for-media-stream")  # a camera, no permission
    try:
        with serve(replay(SQUAT)) as server:
            invited = invite(server)
            with guarded_page(blocked, "patient-blocked-camera") as (page, _):
                page.goto(invited.link)
                text = ended_with(page, "address bar")
                page.screenshot(path=str(artifact("live-patient-blocked-camera.png")))
                assert page.evaluate("window.live.streamState") == "refused"
    finally:
        blocked.close()
    assert "allow the camera in your browser's address bar" in text.lower(), text


def test_an_expired_link_says_so_and_is_not_retried(camera_browser: Any, serve: Any) -> None:
    with serve(replay(SQUAT)) as server:
        invited = invite(server, ttl_s=45.0)
        with guarded_page(camera_browser, "patient-expired", permissions=["camera"]) as (page, _):
            log = SocketLog()
            log.attach(page)
            page.goto(invited.link)
            page.wait_for_function(LIVE, timeout=40000)
            text = ended_with(page, "expired", timeout=60000)
            opened = len(log.urls)
            page.wait_for_timeout(3000)
            assert len(log.urls) == opened, log.urls  # never retried
            assert page.is_hidden("#finish")
            page.screenshot(path=str(artifact("live-patient-expired.png")))
    assert "This link has expired. Ask your clinician for a new link." in text, text


def test_a_revoked_link_says_the_clinician_withdrew_it(camera_browser: Any, serve: Any) -> None:
    with serve(replay(SQUAT)) as server:
        invited = invite(server)
        with guarded_page(camera_browser, "patient-revoked", permissions=["camera"]) as (page, _):
            page.goto(invited.link)
            page.wait_for_function(LIVE, timeout=60000)
            with httpx.Client(base_url=server.base,
                              headers={"Authorization": f"Bearer {invited.clinician}"}) as http:
                r = http.delete(f"/api/sessions/{invited.session_id}/invites/{invited.invite_id}")
                assert r.status_code in (200, 204), r.text
            text = ended_with(page, "withdrawn")
            page.screenshot(path=str(artifact("live-patient-revoked.png")))
            # the same link opened again: the server refuses its handshake (a bare 1006 to a page)
            page.reload()
            again = ended_with(page, "no longer works", timeout=60000)
    assert "Ask your clinician for a new link" in text and "Ask your clinician for a new link" in again


def test_a_session_the_clinician_stops_tells_the_patient(camera_browser: Any, serve: Any) -> None:
    with serve(replay(SQUAT)) as server:
        invited = invite(server)
        with guarded_page(camera_browser, "patient-stopped", permissions=["camera"]) as (page, _):
            page.goto(invited.link)
            page.wait_for_function(LIVE, timeout=60000)
            wait_state(server, invited, "recording")
            with httpx.Client(base_url=server.base,
                              headers={"Authorization": f"Bearer {invited.clinician}"}) as http:
                assert http.post(f"/api/sessions/{invited.session_id}/stop").status_code == 200
            text = ended_with(page, "ended this session")
            page.screenshot(path=str(artifact("live-patient-stopped.png")))
            assert page.evaluate("window.live.streamState") == "ended"
    assert "Your clinician has ended this session" in text, text


def test_a_second_device_takes_over_and_the_first_says_where_to_carry_on(camera_browser: Any,
                                                                       serve: Any) -> None:
    with serve(replay(SQUAT)) as server:
        invited = invite(server)
        with guarded_page(camera_browser, "patient-first", permissions=["camera"]) as (first, _), \
                guarded_page(camera_browser, "patient-second", permissions=["camera"]) as (second, _):
            first.goto(invited.link)
            first.wait_for_function(LIVE, timeout=60000)
            second.goto(invited.link)
            text = ended_with(first, "another device", timeout=60000)
            second.wait_for_function(LIVE, timeout=30000)
            first.wait_for_timeout(2000)
            assert first.evaluate("window.live.streamState") == "refused"  # not retried: no tug of war
            assert second.evaluate("window.live.streamState") == "live"
            first.screenshot(path=str(artifact("live-patient-taken-over.png")))
    assert "opened on another device" in text and "reload this page" in text, text


class DroppingProxy:
    """A TCP proxy on loopback ``port`` in front of the server's ``target`` port, whose connections
    can all be cut at once (``drop``): the patient's network goes away, the server stays up."""

    def __init__(self, port: int, target: int) -> None:
        self.port = port
        self.target = target
        self._conns: list[socket.socket] = []
        self._lock = threading.Lock()
        self._listener = socket.create_server(("127.0.0.1", port))
        self._listener.settimeout(0.2)
        self._stop = threading.Event()
        threading.Thread(target=self._accept, daemon=True, name="dropping-proxy").start()

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                client, _ = self._listener.accept()
                upstream = socket.create_connection(("127.0.0.1", self.target))
            except OSError:
                continue
            with self._lock:
                self._conns += [client, upstream]
            for a, b in ((client, upstream), (upstream, client)):
                threading.Thread(target=_pipe, args=(a, b), daemon=True).start()

    def drop(self) -> None:
        with self._lock:
            conns, self._conns = self._conns, []
        for s in conns:
            _shut(s)
            s.close()

    def close(self) -> None:
        self._stop.set()
        self.drop()
        self._listener.close()


def _shut(s: socket.socket) -> None:
    with suppress(OSError):
        s.shutdown(socket.SHUT_RDWR)


def _pipe(a: socket.socket, b: socket.socket) -> None:
    try:
        while data := a.recv(65536):
            b.sendall(data)
    except OSError:
        pass
    finally:
        _shut(a)
        _shut(b)


@contextmanager
def proxied(port: int, target: int) -> Iterator[DroppingProxy]:
    proxy = DroppingProxy(port, target)
    try:
        yield proxy
    finally:
        proxy.close()


def test_a_lost_connection_says_so_and_the_session_resumes(camera_browser: Any, serve: Any) -> None:
    proxy_port = free_port()
    with serve(replay(SQUAT), allowed_origins=(f"http://127.0.0.1:{proxy_port}",)) as server, \
            proxied(proxy_port, int(server.base.rsplit(":", 1)[1])) as proxy, \
            guarded_page(camera_browser, "patient-resume", permissions=["camera"]) as (page, _):
        invited = invite(server)
        page.goto(invited.link.replace(server.base, f"http://127.0.0.1:{proxy_port}"))
        page.wait_for_function(LIVE, timeout=60000)
        wait_state(server, invited, "recording")
        proxy.drop()
        text = ended_with(page, "Reconnecting")
        page.screenshot(path=str(artifact("live-patient-reconnecting.png")))
        page.wait_for_function(LIVE + " && window.live.reconnects >= 1", timeout=30000)
        wait_state(server, invited, "recording")
        page.wait_for_timeout(500)
        banner = page.inner_text("[data-testid=banner]") if page.is_visible("[data-testid=banner]") else ""
    assert "your session carries on" in text, text
    assert "Reconnecting" not in banner, banner
