"""Every page: served by the app with its security headers, nothing from elsewhere, no script
errors, legible at 1280x720 and 1920x1080 (no sideways scrolling), operable by keyboard."""

from __future__ import annotations

from typing import Any

import httpx
import pytest

from tests.browser.conftest import ROOT, artifact, guarded_page, replay

SQUAT = ROOT / "examples" / "squat_soma.npz"
PAGES = ["/", "/live", "/kiosk", "/sessions", "/admin"]
VENDORED = [("/vendor/mediapipe-pose/pose.js", "javascript"),
            ("/vendor/mediapipe-pose/pose_solution_simd_wasm_bin.wasm", "application/wasm"),
            ("/vendor/uplot/uPlot.esm.js", "javascript"), ("/vendor/msgpack/index.mjs", "javascript")]


def test_pages_and_vendored_libraries_are_served_with_a_strict_policy(serve: Any) -> None:
    with serve(replay(SQUAT), no_auth=True) as server, httpx.Client(base_url=server.base) as http:
        for path in PAGES:
            r = http.get(path)
            assert r.status_code == 200 and r.headers["content-type"].startswith("text/html"), path
            assert "default-src 'self'" in r.headers["content-security-policy"]
            head = r.text.split("<body")[0]
            assert "http" not in head, f"{path}: an absolute URL in <head>"
        for lib, kind in VENDORED:
            r = http.get(lib)
            assert r.status_code == 200 and kind in r.headers["content-type"], (lib, r.headers)
        assert http.get("/vendor/uplot/../package.json").status_code == 404  # only the built files
        assert http.get("/vendor/mediapipe-pose/../../uplot/package.json").status_code == 404


@pytest.mark.parametrize("size", [(1280, 720), (1920, 1080)])
@pytest.mark.parametrize("path", PAGES)
def test_each_page_loads_cleanly_and_fits_the_screen(browser: Any, serve: Any, path: str,
                                                     size: tuple[int, int]) -> None:
    with serve(replay(SQUAT), no_auth=True) as server, \
            guarded_page(browser, f"page{path.replace('/', '-')}", viewport=size) as (page, guard):
        page.goto(server.base + path)
        page.wait_for_load_state("networkidle")
        page.wait_for_timeout(500)
        errors = [c for c in guard.console if c.startswith(("error", "pageerror"))]
        assert not errors, errors
        assert page.evaluate("document.documentElement.scrollWidth <= window.innerWidth + 1")
        page.screenshot(path=str(artifact(f"page{path.replace('/', '-') or '-index'}-{size[0]}.png")))


def test_the_live_page_is_operable_by_keyboard(browser: Any, serve: Any) -> None:
    with serve(replay(SQUAT), no_auth=True) as server, guarded_page(browser, "live-keyboard") as (page, _):
        page.goto(f"{server.base}/live?exercise=squat")
        page.wait_for_function("window.live.streamState === 'live'", timeout=15000)
        reached = []
        for _ in range(12):
            page.keyboard.press("Tab")
            reached.append(page.evaluate("document.activeElement.id || document.activeElement.textContent"))
        assert {"source", "exercise", "targets-button", "reset-reps"} <= set(reached), reached
        page.focus("#targets-button")
        page.keyboard.press("Enter")
        assert page.is_visible("#targets")
        assert page.get_attribute("#targets-button", "aria-expanded") == "true"
        page.focus("#exercise")
        page.select_option("#exercise", "elbow_flexion")
        page.wait_for_selector("[data-testid=card-elbow_flex_r]")
        assert "exercise=elbow_flexion" in page.url
