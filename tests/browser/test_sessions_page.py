"""The sessions page (/sessions) in real Chromium against the real app: sessions are made through
the REST API (imports of the example recordings, a live recording of the replayed stream), then
listed, filtered, paged, opened, plotted and exported in the browser.

Auth is on in every test: a clinician key made through the store is typed into the page's key
dialog, as a user would.
"""

from __future__ import annotations

import datetime as dt
import re
import time
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlsplit

import httpx
from playwright.sync_api import expect

from core.filters import FilterSpec
from core.tables import load_table
from service.store import Role, provenance_for
from tests.browser.conftest import ROOT, Server, artifact, guarded_page, replay

SQUAT = ROOT / "examples" / "squat_soma.npz"
WALK = ROOT / "examples" / "walk_soma.npz"
READY = 20_000  # ms: a page has loaded what it shows


def clinician(server: Server) -> str:
    return server.store.create_api_key(name="clinician", role=Role.CLINICIAN)[1]


def api(server: Server, key: str) -> httpx.Client:
    return httpx.Client(base_url=server.base, timeout=60, headers={"Authorization": f"Bearer {key}"})


def import_npz(http: httpx.Client, path: Path, *, subject: str, exercise: str) -> dict[str, Any]:
    params = {"subject": subject, "exercise": exercise, "consent_by": "physio A", "table": "soma_gemx"}
    made = http.post("/api/sessions/import", params=params, content=path.read_bytes())
    assert made.status_code == 201, made.text
    return dict(made.json())


def sign_in(page: Any, key: str) -> None:
    """Type the key into the page's key dialog (it opens because the page has no key yet)."""
    dialog = page.get_by_test_id("key-dialog")
    expect(dialog).to_be_visible(timeout=READY)
    page.get_by_test_id("key-input").fill(key)
    page.get_by_test_id("key-input").press("Enter")
    expect(dialog).to_be_hidden()


def query(page: Any) -> dict[str, list[str]]:
    return parse_qs(urlsplit(page.url).query)


def wait_ready(page: Any, view: str) -> None:
    page.wait_for_selector(f"body[data-view='{view}'][data-ready='{view}']", timeout=READY)


def test_the_list_filters_pages_and_keeps_its_view_in_the_url(serve: Any, browser: Any) -> None:
    with serve(replay(SQUAT, speed=1.0), no_auth=False) as server:
        key = clinician(server)
        with api(server, key) as http:
            made = [import_npz(http, SQUAT, subject=s, exercise=e)
                    for s, e in (("P-ada", "squats"), ("P-bo", "squats"), ("P-cy", "sit to stand"))]
        with guarded_page(browser, "sessions-list") as (page, _):
            page.goto(f"{server.base}/sessions")
            bad = page.get_by_test_id("key-input")
            expect(bad).to_be_visible(timeout=READY)
            page.keyboard.press("Escape")  # closing the dialog leaves a way back to it, in words
            expect(page.get_by_test_id("page-status")).to_have_text("An API key is needed to see sessions.")
            page.get_by_test_id("sign-in").click()
            expect(bad).to_be_focused()
            bad.fill("jak_not_a_real_key")  # a wrong key is refused in words, and asked again
            bad.press("Enter")
            expect(page.get_by_test_id("key-error")).to_contain_text("not accepted")
            page.screenshot(path=str(artifact("sessions-key-dialog.png")))
            device = server.store.create_api_key(name="camera", role=Role.DEVICE)[1]
            bad.fill(device)  # a valid key of a role that may not read sessions: said so
            bad.press("Enter")
            expect(page.get_by_test_id("key-error")).to_contain_text("device key: it cannot open sessions")
            sign_in(page, key)
            wait_ready(page, "list")
            rows = page.get_by_test_id("session-row")
            expect(rows).to_have_count(3)
            expect(page.get_by_test_id("list-count")).to_have_text("Showing 1–3 of 3 sessions")
            expect(page.get_by_test_id("who")).to_contain_text("clinician")
            # newest first; each row in words; key figures come from the summaries
            first = rows.first
            expect(first).to_contain_text("P-cy")
            expect(first).to_contain_text("Finished")
            expect(first).to_contain_text("300")
            for s in made:
                cell = page.locator(f"td[data-testid='key-figure'][data-id='{s['id']}']")
                expect(cell).to_have_text("3 repetitions", timeout=READY)
            page.screenshot(path=str(artifact("sessions-list.png")))

            # filter by subject: the list narrows and the URL says so
            page.get_by_test_id("filter-subject").fill("P-bo")
            page.get_by_test_id("filter-subject").press("Enter")
            expect(rows).to_have_count(1)
            expect(rows.first).to_contain_text("P-bo")
            expect(page.get_by_test_id("list-count")).to_have_text("Showing 1–1 of 1 session")
            assert query(page) == {"subject": ["P-bo"]}

            # the URL is the view: reloading it (a bookmark, a shared link) shows the same
            page.reload()
            wait_ready(page, "list")
            expect(rows).to_have_count(1)
            expect(page.get_by_test_id("filter-subject")).to_have_value("P-bo")

            # exercise and state, and dates (local days, as the browser's date inputs)
            page.get_by_test_id("clear-filters").click()
            expect(rows).to_have_count(3)
            page.get_by_test_id("filter-exercise").fill("squats")
            page.get_by_test_id("filter-state").select_option("stopped")
            page.get_by_test_id("apply-filters").click()
            expect(rows).to_have_count(2)
            assert query(page) == {"exercise": ["squats"], "state": ["stopped"]}
            page.get_by_test_id("filter-state").select_option("recording")
            page.get_by_test_id("apply-filters").click()
            expect(page.get_by_test_id("list-count")).to_have_text("No sessions match these filters.")
            today = dt.datetime.fromtimestamp(made[0]["created_at"]).date()
            page.goto(f"{server.base}/sessions?since={today}&until={today}")
            wait_ready(page, "list")
            expect(rows).to_have_count(3)
            expect(page.get_by_test_id("filter-since")).to_have_value(str(today))
            page.goto(f"{server.base}/sessions?since={today + dt.timedelta(days=1)}")
            wait_ready(page, "list")
            expect(rows).to_have_count(0)

            # paging
            page.goto(f"{server.base}/sessions?limit=2")
            wait_ready(page, "list")
            expect(page.get_by_test_id("list-count")).to_have_text("Showing 1–2 of 3 sessions")
            expect(page.get_by_test_id("prev-page")).to_be_disabled()
            page.get_by_test_id("next-page").click()
            expect(page.get_by_test_id("list-count")).to_have_text("Showing 3–3 of 3 sessions")
            assert query(page) == {"limit": ["2"], "offset": ["2"]}
            expect(page.get_by_test_id("next-page")).to_be_disabled()
            page.go_back()  # history works like pages
            expect(page.get_by_test_id("list-count")).to_have_text("Showing 1–2 of 3 sessions")

            # keyboard: Tab from the filter buttons reaches the first row; Enter opens it
            page.get_by_test_id("clear-filters").focus()
            page.keyboard.press("Tab")
            focused = page.evaluate("document.activeElement.dataset.id")
            assert focused == page.evaluate("window.sessionsPage.items[0].id")
            page.keyboard.press("Enter")
            wait_ready(page, "detail")
            assert query(page)["id"] == [focused]
            page.get_by_test_id("back-to-list").click()
            wait_ready(page, "list")
            expect(page.get_by_test_id("list-count")).to_have_text("Showing 1–2 of 3 sessions")


def test_a_session_shows_its_summary_plots_its_angles_and_downloads(serve: Any, browser: Any) -> None:
    with serve(replay(SQUAT, speed=1.0), no_auth=False) as server:
        key = clinician(server)
        with api(server, key) as http:
            session = import_npz(http, SQUAT, subject="P-dee", exercise="squats")
            csv = http.get(f"/api/sessions/{session['id']}/angles.csv").text
        csv_rows = len(csv.splitlines()) - 1
        urls: list[str] = []
        with guarded_page(browser, "sessions-detail") as (page, guard):
            page.on("request", lambda r: urls.append(r.url))
            page.goto(f"{server.base}/sessions?id={session['id']}")
            sign_in(page, key)
            wait_ready(page, "detail")
            expect(page.get_by_test_id("detail-title")).to_contain_text("P-dee")
            expect(page.get_by_test_id("meta-state")).to_have_text("Finished")
            expect(page.get_by_test_id("meta-consent")).to_contain_text("physio A")
            expect(page.get_by_test_id("prov-table")).to_have_text("soma_gemx version 1.0.0")
            expect(page.get_by_test_id("prov-status")).to_contain_text("published")
            expect(page.get_by_test_id("not-validated")).to_be_hidden()  # a published table
            expect(page.get_by_test_id("state-banner")).to_be_hidden()

            # the summary: three squats, per-rep ROM, channels marked by how far to trust them
            expect(page.get_by_test_id("rep-count")).to_have_text("3")
            expect(page.get_by_test_id("rep-row")).to_have_count(3)
            expect(page.get_by_test_id("gait")).to_be_hidden()
            knee = page.locator("tr[data-testid='channel-row'][data-name='knee_angle_r']")
            expect(knee).to_contain_text("Knee flexion (right)")
            expect(knee).to_contain_text("clinical")
            off_axis = page.locator("tr[data-testid='channel-row'][data-name='knee_c1_r']")
            expect(off_axis.locator(".badge")).to_have_text("informational")
            summary = page.evaluate("window.sessionsPage.summary")
            assert summary["repetitions"]["count"] == 3

            page.evaluate("window.scrollTo(0, 0)")
            page.screenshot(path=str(artifact("sessions-detail.png")))
            page.screenshot(path=str(artifact("sessions-detail-full.png")), full_page=True)

            # the angle plot: a uPlot canvas with the knee and hip flexions, one point per CSV row
            expect(page.locator("[data-testid='angle-plot'] canvas")).to_have_count(1)
            plotted = page.evaluate("window.sessionsPage.angles.plotted")
            assert sorted(plotted) == ["hip_flexion_l", "hip_flexion_r", "knee_angle_l", "knee_angle_r"]
            lengths = page.evaluate("window.sessionsPage.plots.angles.data.map(d => d.length)")
            assert lengths == [csv_rows] * 5 and csv_rows == 300
            page.get_by_label("Elbow flexion (right)").check()  # ticking a channel adds a series
            assert page.evaluate("window.sessionsPage.plots.angles.series.length") == 6


            # exports go through the key header: the file, never a key in a URL
            with page.expect_download() as info:
                page.get_by_test_id("download-csv").click()
            download = info.value
            assert download.suggested_filename == f"{session['id']}.csv"
            text = Path(download.path()).read_text(encoding="utf-8")
            header = text.splitlines()[0].split(",")
            assert header[0] == "time" and "knee_angle_r" in header and "hip_flexion_l" in header
            assert len(text.splitlines()) == csv_rows + 1
            expect(page.get_by_test_id("download-status")).to_have_text(f"Saved {session['id']}.csv.")
            with page.expect_download() as info:
                page.get_by_test_id("download-mot").click()
            assert "endheader" in Path(info.value.path()).read_text(encoding="utf-8")
            assert not [u for u in urls if key in u or "ticket=" in u], urls

            # a key revoked (by an admin, over REST) while the page is open: the next request asks
            # for a key, then goes on
            admin = server.store.create_api_key(name="admin", role=Role.ADMIN)[1]
            with api(server, admin) as http:
                revoked = http.delete(f"/api/keys/{server.store.list_api_keys()[0].id}")
                assert revoked.status_code in (200, 204), revoked.text
            again = clinician(server)
            with page.expect_download() as info:
                page.get_by_test_id("download-csv").click()
                sign_in(page, again)
            assert info.value.suggested_filename == f"{session['id']}.csv"

            # back to the list; an unknown session says so in words
            page.get_by_test_id("back-to-list").click()
            wait_ready(page, "list")
            expect(page.get_by_test_id("session-row")).to_have_count(1)
            page.goto(f"{server.base}/sessions?id=no-such-id")
            wait_ready(page, "detail")
            expect(page.get_by_test_id("detail-error")).to_contain_text("no such session")
            assert not [c for c in guard.console if c.startswith("pageerror")], guard.console


def test_a_walk_shows_gait_and_a_recording_says_so_until_refreshed(serve: Any, browser: Any) -> None:
    with serve(replay(SQUAT, speed=2.0), no_auth=False) as server:
        key = clinician(server)
        with api(server, key) as http:
            walk = import_npz(http, WALK, subject="P-eve", exercise="walking")
            # a session on a table that is not validated (MediaPipe's geometric one), not started
            table = load_table("mediapipe_landmarks")
            unvalidated = server.store.create_session(
                subject="P-fay", exercise="squats", consent={"given": True, "by": "physio B"},
                provenance=provenance_for(table, estimator="mediapipe", model_version=None,
                                          filter=FilterSpec(), source="camera 0"))
            # a live recording of the replayed stream
            deadline = time.monotonic() + 30
            while not http.get("/health").json()["streams"].get("live", {}).get("frames"):
                assert time.monotonic() < deadline, "the replayed stream never produced frames"
                time.sleep(0.1)
            live = http.post("/api/sessions", json={"subject": "P-gus", "exercise": "squats",
                                                    "consent": {"given": True, "by": "physio C"}}).json()
            assert http.post(f"/api/sessions/{live['id']}/start").status_code == 200
        with guarded_page(browser, "sessions-gait", viewport=(1920, 1080)) as (page, _):
            page.goto(f"{server.base}/sessions?id={unvalidated.id}")
            sign_in(page, key)
            wait_ready(page, "detail")
            warning = page.get_by_test_id("not-validated")
            expect(warning).to_be_visible()
            expect(warning).to_contain_text("NOT VALIDATED")
            expect(warning).to_contain_text("geometric")
            expect(page.get_by_test_id("state-banner")).to_contain_text("not started")

            page.goto(f"{server.base}/sessions?id={live['id']}")
            wait_ready(page, "detail")
            banner = page.get_by_test_id("state-banner")
            expect(banner).to_contain_text("still recording")
            expect(page.get_by_test_id("summary-status")).to_contain_text("when the recording stops")
            with api(server, key) as http:
                time.sleep(0.5)
                assert http.post(f"/api/sessions/{live['id']}/stop").status_code == 200
            page.get_by_test_id("refresh").click()
            expect(banner).to_be_hidden(timeout=READY)
            expect(page.get_by_test_id("meta-state")).to_have_text("Finished")
            expect(page.get_by_test_id("page-status")).to_contain_text("now “Finished”")
            expect(page.locator("[data-testid='angle-plot'] canvas")).to_have_count(1)

            page.goto(f"{server.base}/sessions?id={walk['id']}")
            wait_ready(page, "detail")
            gait = page.get_by_test_id("gait")
            expect(gait).to_be_visible()
            expect(page.get_by_test_id("gait-cadence")).to_have_text(re.compile(r"^1[01]\d steps/min$"))
            # the synthetic walk's root is metric: 1.2 m/s over its gait cycles
            expect(page.get_by_test_id("gait-speed")).to_have_text(re.compile(r"^1\.[12]\d m/s"))
            for joint in ("knee_angle", "hip_flexion"):
                figure = page.get_by_test_id(f"waveform-{joint}")
                expect(figure.locator("canvas")).to_have_count(1)
                words = page.get_by_test_id(f"waveform-words-{joint}")
                expect(words).to_contain_text("Right: orange solid line")
                expect(words).to_contain_text("Left: blue dashed line")
            dashes = page.evaluate("window.sessionsPage.plots.waveform_knee_angle.series"
                                   ".map(s => s.dash || [])")
            assert dashes[1] == [] and dashes[4] == [12, 7]  # right mean solid, left mean dashed
            page.screenshot(path=str(artifact("sessions-gait.png")), full_page=True)
