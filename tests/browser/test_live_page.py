"""The live feedback page in real headless Chromium, against the real app on loopback."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlsplit

import httpx
import msgpack
import numpy as np
import pytest

from core.io.recording import Recording, save_recording
from core.synthetic import pose_from_angles, squat_angles
from core.tables import load_table
from service.capture.worker import WorkerConfig
from service.store import Role
from tests.browser.conftest import ROOT, SocketLog, artifact, guarded_page, replay
from tests.browser.layout import font_px, layout_problems
from tests.service.serving import free_port

SQUAT = ROOT / "examples" / "squat_soma.npz"
ANSWERED = "window.live.diag.sentMessages >= 20 && window.live.latest && window.live.latest.valid"


def values_of(page: Any) -> list[str]:
    return page.eval_on_selector_all("[data-testid^=value-] .num", "els => els.map(e => e.textContent)")


def test_the_live_page_shows_changing_numbers_and_a_growing_chart(browser: Any, serve: Any) -> None:
    with serve(replay(SQUAT, speed=1.0), no_auth=True) as server, guarded_page(browser, "live") as (page, _):
        page.goto(f"{server.base}/live?exercise=squat")
        page.wait_for_function("window.live && window.live.diag.loadToFirstAngleMs !== null", timeout=15000)
        first = values_of(page)
        points_before = page.evaluate("document.querySelector('#chart canvas') !== null")
        page.wait_for_timeout(1500)
        second = values_of(page)
        assert points_before
        assert any(v not in ("—", "") for v in second), second
        assert first != second, "the numbers did not change"
        n1, points1 = page.evaluate("[window.live.diag.framesRendered, window.live.diag.chartPoints]")
        page.wait_for_timeout(1000)
        n2, points2 = page.evaluate("[window.live.diag.framesRendered, window.live.diag.chartPoints]")
        assert n2 > n1 and points2 >= points1 + 15, (points1, points2)  # 30 frames/s into a 10 s window
        assert page.is_hidden("[data-testid=warning]")  # soma_gemx is published: no warning
        page.screenshot(path=str(artifact("live.png")))
        print(page.evaluate("JSON.stringify(window.live.diag)"))


def _decoded(payloads: list[bytes | str]) -> list[dict[str, Any]]:
    return [msgpack.unpackb(p) for p in payloads if isinstance(p, bytes)]


def test_in_browser_mediapipe_sends_landmarks_only_and_gets_angles_back(camera_browser: Any,
                                                                        serve: Any) -> None:
    with serve(replay(SQUAT), no_auth=True) as server, \
            guarded_page(camera_browser, "live-webcam", permissions=["camera"]) as (page, _):
        log = SocketLog()
        log.attach(page)
        page.goto(f"{server.base}/live?source=webcam&exercise=squat")
        page.wait_for_function(ANSWERED, timeout=60000)
        page.wait_for_timeout(1000)
        diag = page.evaluate("window.live.diag")
        ingest = [s for sid, s in server.runtime.streams.items() if sid != "live"]
        page.screenshot(path=str(artifact("live-webcam.png")))
        page.select_option("[data-testid=source]", "server")  # switch: the camera is released
        page.wait_for_function("window.live.streamState === 'live' "
                               "&& window.live.diag.path.includes('/ws/live')", timeout=15000)
        assert page.evaluate("document.querySelector('#video').srcObject === null")
    assert ingest and ingest[0].frames_in >= 20, "landmark frames did not reach the server"
    info = ingest[0].extractor.info  # the page sends its image size: the body-model fit
    assert (info.estimator, info.table) == ("browser-mediapipe-fit", "mediapipe_fit"), info
    assert [u for u in log.urls if "/ws/ingest" in u] and not [u for u in log.urls if "/ws/camera" in u]
    frames = _decoded(log.sent)
    assert len(frames) >= 20
    for f in frames:  # only landmarks leave the page: no image bytes of any kind
        assert set(f) <= {"t", "world", "visibility", "image"}, sorted(f)
        assert f["world"] is None or len(f["world"]) == 33 * 3 * 4
        assert f.get("image") is None or len(f["image"]) == 33 * 3 * 4
    assert max(len(p) for p in log.sent) < 4096
    back = [m for m in _decoded(log.received) if m.get("type") == "frame"]
    assert sum(m["valid"] for m in back) >= 10, "no valid angle frames came back"
    assert diag["imageBytesSent"] == 0 and diag["poseFps"] > 1
    print(diag)


def test_the_jpeg_fallback_sends_frames_and_gets_angles_back(camera_browser: Any, serve: Any) -> None:
    with serve(replay(SQUAT), no_auth=True) as server, \
            guarded_page(camera_browser, "live-jpeg", permissions=["camera"]) as (page, _):
        log = SocketLog()
        log.attach(page)
        page.goto(f"{server.base}/live?source=jpeg&exercise=squat")
        page.wait_for_function(ANSWERED, timeout=60000)

        def cameras() -> list[Any]:
            return [s for sid, s in server.runtime.streams.items() if sid != "live"]

        def valid_back() -> int:
            return sum(m["valid"] for m in _decoded(log.received) if m.get("type") == "frame")

        # the server's MediaPipe worker keeps up with the page only on an idle machine: wait
        # (bounded) for enough frames rather than reading the counts at the first answer
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline and not (
                cameras() and cameras()[0].frames_in >= 5 and valid_back() >= 5):
            page.wait_for_timeout(250)
        diag = page.evaluate("window.live.diag")
        found = cameras()
    assert found and found[0].frames_in >= 5
    assert [u for u in log.urls if "/ws/camera" in u]
    jpegs = [f["jpeg"] for f in _decoded(log.sent) if "jpeg" in f]
    assert len(jpegs) >= 20 and all(j[:2] == b"\xff\xd8" for j in jpegs)
    assert valid_back() >= 5
    print(diag)


def squats_recording(path: Path, *, reps: int, lead_s: float = 6.0, squats_s: float = 15.0) -> Path:
    """A synthetic SOMA recording: ``lead_s`` standing, ``reps`` squats, 2 s standing."""
    table = load_table("soma_gemx")
    segments = tuple(table.skeleton.roles.values())
    t = np.arange(int((lead_s + squats_s + 2.0) * 30)) / 30.0
    R = pose_from_angles(table, squat_angles(np.clip(t - lead_s, 0.0, None), reps=reps, duration_s=squats_s),
                         segments=segments)
    rest = np.broadcast_to(np.eye(3), (len(segments), 3, 3)).copy()
    root = np.tile([0.0, -0.9, 3.0], (len(t), 1))
    save_recording(path, Recording(R=R, t=t, segments=segments, root=root, rest=rest, body_model="SOMA",
                                   source=f"synthetic: {reps} squats (tests/browser)"), float32=True)
    return path


def test_the_repetition_counter_reaches_the_number_of_squats(browser: Any, serve: Any,
                                                             tmp_path: Path) -> None:
    rec = squats_recording(tmp_path / "squats5.npz", reps=5, lead_s=12.0)  # 6 s to join at 2x
    with serve(replay(rec, speed=2.0, loop=False), no_auth=True) as server, \
            guarded_page(browser, "live-reps") as (page, _):
        page.goto(f"{server.base}/live?exercise=squat")
        page.wait_for_function("window.live.latest !== null", timeout=15000)
        assert page.evaluate("window.live.latest.t") < 11.0, "the page joined after the squats began"
        page.wait_for_function("window.live.streamState === 'stalled'", timeout=30000)  # the replay ended
        reps = page.inner_text("[data-testid=reps]")
        rom = page.inner_text("[data-testid=rep-rom]")
        banner = page.inner_text("[data-testid=banner]")
        page.screenshot(path=str(artifact("live-reps.png")))
    assert reps == "5"
    assert "right 9" in rom and "left 9" in rom, rom  # knee 5 -> 95 degrees: about 90 of ROM
    assert "stalled" in banner.lower()


def test_an_impossible_knee_reads_out_of_range_never_as_a_number(browser: Any, serve: Any,
                                                                 tmp_path: Path) -> None:
    """A replay whose right knee is held hyperextended at -60 degrees (plausible: from -30) for
    its middle seconds: the card says "out of range" there, shows numbers before, and never
    shows a number beyond the joint's limits (docs/protocol.md, frame ``implausible``)."""
    table = load_table("soma_gemx")
    segments = tuple(table.skeleton.roles.values())
    t = np.arange(12 * 30) / 30.0
    targets = squat_angles(t, reps=2, duration_s=12.0)
    knee = np.array(targets["knee_angle_r"], dtype=np.float64)
    knee[(t > 3.0) & (t < 9.0)] = -60.0
    targets["knee_angle_r"] = knee
    rest = np.broadcast_to(np.eye(3), (len(segments), 3, 3)).copy()
    R = pose_from_angles(table, targets, segments=segments, rest=rest)
    rec = tmp_path / "hyperextended.npz"
    save_recording(rec, Recording(R=R, t=t, segments=segments, rest=rest, body_model="SOMA",
                                  source="synthetic: a hyperextended knee (tests/browser)"), float32=True)
    knee_card = "[data-testid=value-knee_angle_r] .num"
    with serve(replay(rec, speed=1.0), no_auth=True) as server, \
            guarded_page(browser, "live-range") as (page, _):
        page.goto(f"{server.base}/live?exercise=squat")
        page.wait_for_function(f"document.querySelector('{knee_card}')?.textContent === 'out of range'",
                               timeout=20000)
        page.screenshot(path=str(artifact("live-out-of-range.png")))
        shown = []
        for _ in range(40):  # 6 s of the loop: numbers come back, none beyond -30
            shown.append(page.inner_text(knee_card))
            page.wait_for_timeout(150)
    numbers = [float(v) for v in shown if v not in ("out of range", "—")]
    assert numbers, shown
    assert min(numbers) >= -30.0, shown


def test_the_page_reconnects_after_a_server_restart_and_resyncs(browser: Any, tmp_path: Path) -> None:
    port = free_port()
    data = tmp_path / "data"
    inst = f"brestart{os.getpid()}"

    def start() -> subprocess.Popen[bytes]:
        with open(tmp_path / "server.log", "ab") as log:
            return subprocess.Popen(
                [sys.executable, "-m", "service", "--source", f"replay:{SQUAT}", "--table", "soma_gemx",
                 "--no-auth", "--port", str(port), "--data-dir", str(data), "--instance", inst,
                 "--log-level", "warning"], cwd=ROOT, stdout=log, stderr=log)

    server = start()
    try:
        with guarded_page(browser, "live-restart") as (page, _):
            _wait_http(port)
            page.goto(f"http://127.0.0.1:{port}/live", timeout=30000)
            page.wait_for_function("window.live.streamState === 'live'", timeout=20000)
            hellos = page.evaluate("window.live.hellos")
            server.send_signal(signal.SIGTERM)
            server.wait(20)
            page.wait_for_function("['reconnecting', 'stalled'].includes(window.live.streamState)",
                                   timeout=10000)
            assert page.is_visible("[data-testid=banner]")
            assert page.inner_text("[data-testid=value-knee_angle_r] .num") == "—"  # no stale numbers
            server = start()
            page.wait_for_function(f"window.live.streamState === 'live' && window.live.hellos > {hellos} "
                                   "&& window.live.reconnects >= 1", timeout=30000)
            page.wait_for_function("document.querySelector('[data-testid=value-knee_angle_r] .num')"
                                   ".textContent !== '—'", timeout=10000)
            assert page.is_hidden("[data-testid=banner]")
    finally:
        server.send_signal(signal.SIGTERM)
        server.wait(20)


def _wait_http(port: int, timeout: float = 30.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=1):
                return True
        except OSError:
            time.sleep(0.2)
    raise AssertionError(f"the server did not listen on port {port}")


def test_a_patient_link_records_their_own_session_from_their_webcam(browser: Any, camera_browser: Any,
                                                                     serve: Any) -> None:
    with serve(replay(SQUAT)) as server:  # keys required
        _, clinician = server.store.create_api_key(name="physio", role=Role.CLINICIAN)
        with guarded_page(browser, "live-make-link") as (page, _):  # the clinician makes the link
            page.goto(f"{server.base}/live?exercise=squat&targets=knee_angle:70-100")
            page.fill("#key-input", clinician)
            page.click("#key-dialog button")
            page.get_by_test_id("invite-button").click()
            page.get_by_test_id("invite-subject").fill("P-home")
            page.get_by_test_id("invite-by").fill("physio A")
            page.get_by_test_id("invite-create").click()
            assert page.inner_text("#invite-error") == ""  # consent is required first (the form says so)
            assert page.input_value("[data-testid=invite-link]") == ""
            page.get_by_test_id("invite-consent").check()
            page.get_by_test_id("invite-create").click()
            page.wait_for_function("document.querySelector('[data-testid=invite-link]').value !== ''")
            link = page.input_value("[data-testid=invite-link]")
        assert link.startswith(f"{server.base}/live#session=") and "targets=knee_angle%3A70-100" in link
        session_id = parse_qs(urlsplit(link).fragment)["session"][0]
        with guarded_page(camera_browser, "live-patient", permissions=["camera"]) as (page, _):
            log = SocketLog()
            log.attach(page)
            page.goto(link)
            page.wait_for_function(ANSWERED, timeout=60000)
            assert not page.is_visible("#key-dialog")  # the link is all a patient needs
            assert page.is_disabled("[data-testid=source]") and page.is_hidden("[data-testid=invite-button]")
            assert "70–100" in page.inner_text("[data-testid=target-line]")  # the clinician's band
            page.get_by_test_id("finish").click()
            page.wait_for_function("window.live.streamState === 'finished'")
        http = httpx.Client(base_url=server.base, headers={"Authorization": f"Bearer {clinician}"})
        deadline = time.monotonic() + 10
        while (done := http.get(f"/api/sessions/{session_id}").json())["state"] == "recording":
            assert time.monotonic() < deadline, "the session did not end when the patient finished"
            time.sleep(0.2)
        summary = http.get(f"/api/sessions/{session_id}/summary")
        http.close()
    assert all("invite=" in u and "ticket=" not in u for u in log.urls if "/ws/" in u)
    assert done["subject"] == "P-home" and done["consent"]["by"] == "physio A"
    assert done["state"] == "stopped" and done["n_frames"] >= 20
    # the patient's stream: the page sends its image size, so the body-model fit's table
    assert done["provenance"]["table"]["id"] == "mediapipe_fit"
    assert summary.status_code == 200


def test_a_target_band_set_by_the_clinician_says_inside_or_outside_in_words(browser: Any, serve: Any) -> None:
    with serve(replay(SQUAT), no_auth=True) as server, guarded_page(browser, "live-targets") as (page, _):
        page.goto(f"{server.base}/live?exercise=squat&targets=knee_angle:-20-200")
        page.wait_for_function("window.live.streamState === 'live'", timeout=15000)
        page.wait_for_function("document.querySelector('[data-testid=band-knee_angle_r]').textContent"
                               ".includes('IN RANGE')", timeout=5000)
        assert page.get_attribute("[data-testid=card-knee_angle_r]", "data-band") == "inside"
        page.click("#targets-button")
        page.fill("[data-testid=target-lo-knee_angle]", "300")
        page.fill("[data-testid=target-hi-knee_angle]", "320")
        page.click("#targets-apply")
        page.wait_for_function("document.querySelector('[data-testid=band-knee_angle_r]').textContent"
                               ".includes('BELOW target 300–320°')", timeout=5000)
        assert "targets=knee_angle%3A300-320" in page.url  # the link carries the clinician's band


def test_the_server_camera_preview_shows_the_image_with_the_skeleton(browser: Any, serve: Any) -> None:
    with serve(WorkerConfig(source="demo"), no_auth=True, preview=True) as server, \
            guarded_page(browser, "live-preview") as (page, _):
        page.goto(f"{server.base}/live?exercise=gait")
        page.wait_for_function("(() => { const i = document.querySelector('[data-testid=preview]');"
                               " return !i.hidden && i.naturalWidth > 0; })()", timeout=30000)
        page.wait_for_function("window.live.latest && window.live.latest.valid && window.live.latest.kp",
                               timeout=30000)
        page.wait_for_timeout(300)
        drawn = page.evaluate("""(() => { const c = document.querySelector('[data-testid=overlay]');
            const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
            let n = 0; for (let i = 3; i < d.length; i += 4) if (d[i] > 0) n++; return n; })()""")
        assert page.is_hidden("[data-testid=video]")
        assert "geometric" in page.inner_text("[data-testid=warning]")  # MediaPipe: not validated
        body = page.inner_text("body")
        assert body.lower().count("not validated") == 1, body  # once per screen, not on every card
        assert ") (" not in body and "(right" not in body and "(left" not in body, body  # label brackets
        assert "thigh to trunk" in page.inner_text("[data-testid=card-hip_flexion_r] .qualifier")
        # three rows of cards under the warning line still fit 1280x720
        problems = layout_problems(page, ["#warning", *(p for p in CLINICIAN_PARTS if "has-target" not in p)])
        assert not problems, problems
        page.screenshot(path=str(artifact("live-preview.png")))
    assert drawn > 200, "no skeleton was drawn over the preview"


def test_nobody_in_view_blanks_the_numbers_and_says_so(browser: Any, serve: Any) -> None:
    walk = ROOT / "examples" / "walk_soma.npz"  # ends with 2 s of nobody in view, then loops
    with serve(replay(walk, speed=2.0), no_auth=True) as server, \
            guarded_page(browser, "live-nobody") as (page, _):
        page.goto(f"{server.base}/live?exercise=gait")
        page.wait_for_function("window.live.latest && window.live.latest.valid", timeout=15000)
        page.wait_for_function("window.live.latest && !window.live.latest.valid", timeout=20000)
        page.wait_for_function("document.querySelector('[data-testid=banner]').textContent"
                               ".includes('No person')", timeout=5000)  # once nobody was seen for 0.4 s
        banner, values = page.evaluate("[document.querySelector('[data-testid=banner]').textContent, "
                                       "Array.from(document.querySelectorAll('[data-testid^=value-] .num'), "
                                       "e => e.textContent)]")  # one moment: the person may walk back in
        page.screenshot(path=str(artifact("live-nobody.png")))
        page.wait_for_function("window.live.latest.valid", timeout=20000)  # they walk in again
        page.wait_for_timeout(200)
        again = values_of(page)
    assert "No person in view" in banner
    assert values and all(v == "—" for v in values), values
    assert any(v != "—" for v in again)


WALK = ROOT / "examples" / "walk_soma.npz"
SIZES = [(1280, 720), (1920, 1080), (390, 844)]
CLINICIAN_PARTS = ["#source", "#exercise", "#targets-button", "#status", "[data-testid=camera]", ".reps",
                   "#reset-reps", ".card h3", ".card .value", ".card.has-target .band", "#chart"]


def whole_page(page: Any, size: tuple[int, int]) -> None:
    """On a phone the page scrolls (it is one column): make the viewport as tall as the page, so
    that "inside the viewport" means "reachable by scrolling, not cut or covered" (nothing on a
    narrow page is sized by the viewport's height)."""
    if size[0] < 1000:
        height = page.evaluate("document.documentElement.scrollHeight")
        page.set_viewport_size({"width": size[0], "height": max(size[1], height)})
        page.wait_for_timeout(300)


@pytest.mark.parametrize("size", SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
@pytest.mark.parametrize("exercise", ["squat", "gait"])
def test_the_clinician_screen_fits_with_nothing_clipped_or_covered(browser: Any, serve: Any, exercise: str,
                                                                   size: tuple[int, int]) -> None:
    with serve(replay(WALK if exercise == "gait" else SQUAT), no_auth=True) as server, \
            guarded_page(browser, f"live-fit-{exercise}-{size[0]}", viewport=size) as (page, _):
        page.goto(f"{server.base}/live?exercise={exercise}")
        page.wait_for_function("window.live.latest && window.live.latest.valid", timeout=15000)
        page.wait_for_timeout(600)
        camera = page.eval_on_selector("[data-testid=camera]", "e => e.getBoundingClientRect().height")
        whole_page(page, size)
        problems = layout_problems(page, CLINICIAN_PARTS if exercise == "squat"
                                   else [p for p in CLINICIAN_PARTS if "has-target" not in p])
        page.screenshot(path=str(artifact(f"live-clinician-{exercise}-{size[0]}x{size[1]}.png")))
        text = page.inner_text("body")
        assert not problems, problems
        assert camera > 150, f"the camera box is {camera} px high"
        assert page.is_hidden("[data-testid=diag]")  # diagnostics only with ?diag=1
        assert "--preview" not in text and ") (" not in text, text
        if exercise == "squat":
            cue, number = font_px(page, ".card.has-target .cue-word"), font_px(page, ".card .value")
            if size == (1280, 720):
                assert cue >= 36, cue
            assert cue >= 0.75 * number, (cue, number)  # as prominent as the number


def test_no_person_in_view_moves_nothing(browser: Any, serve: Any) -> None:
    boxes = ("Array.from(document.querySelectorAll('.card, .reps, #chart')).map(e => { "
             "const r = e.getBoundingClientRect(); "
             "return [r.left, r.top, r.width, r.height].map(Math.round); })")
    with serve(replay(WALK, speed=2.0), no_auth=True) as server, \
            guarded_page(browser, "live-nobody-still") as (page, _):
        page.goto(f"{server.base}/live?exercise=gait")
        page.wait_for_function("window.live.latest && window.live.latest.valid", timeout=15000)
        page.wait_for_timeout(300)
        before = page.evaluate(boxes)
        page.wait_for_function("!document.querySelector('[data-testid=banner]').hidden "
                               "&& document.querySelector('[data-testid=banner]').textContent"
                               ".includes('No person')", timeout=20000)
        during = page.evaluate(boxes)
    assert before == during, ("the 'No person in view' banner moved the layout", before, during)
