"""The admin page (/admin) in real Chromium against the real app with keys on: an admin signs in,
makes a clinician key (its secret shown once: gone after a reload), the key works against the
API, is revoked there and answers 401 after; a patient link is listed and revoked; the audit log
shows those actions; a non-admin key is refused in plain words; the page fits 1280x720 and a
phone (390x844); it is served under the pages' policy with no inline script; ``/favicon.ico``
answers (a redirect to the SVG every page links). Each failed before the page existed (issue 14,
item 8).
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from typing import Any

import httpx
import pytest

from service.store import Role
from tests.browser.conftest import ROOT, Server, artifact, guarded_page, replay
from tests.browser.layout import layout_problems
from tests.service.serving import CONSENT, bearer

SQUAT = ROOT / "examples" / "squat_soma.npz"
FIRST_KEY_NAME = "first admin (created at first start)"  # service/__main__.py's first key
TIMEOUT_MS = 20_000  # a loaded 2-core machine: generous


@pytest.fixture
def server(serve: Any) -> Iterator[Server]:
    with serve(replay(SQUAT)) as srv:
        yield srv


def _admin_key(server: Server, name: str = "IT desk") -> tuple[str, str]:
    record, key = server.store.create_api_key(name=name, role=Role.ADMIN)
    return record.id, key


def _sign_in(page: Any, server: Server, key: str) -> None:
    page.goto(f"{server.base}/admin")
    page.wait_for_selector("[data-testid=key-dialog][open]", timeout=TIMEOUT_MS)
    page.fill("[data-testid=key-input]", key)
    page.click("[data-testid=key-submit]")


def _ready(page: Any) -> None:
    page.wait_for_function("window.admin && window.admin.ready", timeout=TIMEOUT_MS)


def _confirm(page: Any) -> None:
    page.wait_for_selector("[data-testid=confirm-dialog][open]", timeout=TIMEOUT_MS)
    page.click("[data-testid=confirm-yes]")


def _audit_actions(page: Any) -> list[str]:
    """The actions of the audit log's rows on the page, top to bottom."""
    actions: list[str] = page.eval_on_selector_all("[data-testid=audit-row]",
                                                   "rows => rows.map(r => r.dataset.action)")
    return actions


def _create_key(page: Any, name: str, role: str = "clinician") -> str:
    page.fill("[data-testid=new-name]", name)
    page.select_option("[data-testid=new-role]", role)
    page.click("[data-testid=create-key]")
    page.wait_for_selector("[data-testid=new-key]:not([hidden])", timeout=TIMEOUT_MS)
    secret: str = page.input_value("[data-testid=new-key-secret]")
    return secret


def test_the_admin_page_and_the_favicon_are_served(server: Server) -> None:
    with httpx.Client(base_url=server.base, timeout=30) as http:
        page = http.get("/admin")
        assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
        assert "default-src 'self'" in page.headers["content-security-policy"]
        assert not re.findall(r"<script(?![^>]*\bsrc=)[^>]*>", page.text), "an inline script"
        assert 'href="/admin"' in http.get("/").text  # linked from the index
        icon = http.get("/favicon.ico")
        assert icon.status_code in (301, 302, 307, 308) and icon.headers["location"] == "/static/favicon.svg"
        svg = http.get("/static/favicon.svg")
        assert svg.status_code == 200 and svg.headers["content-type"].startswith("image/svg+xml")
        assert ET.fromstring(svg.text).tag == "{http://www.w3.org/2000/svg}svg"
        for path in ("/", "/admin", "/live", "/kiosk", "/sessions"):
            assert '<link rel="icon" href="/static/favicon.svg"' in http.get(path).text, path


def test_an_admin_makes_a_clinician_key_shown_once_that_works_until_revoked(browser: Any,
                                                                           server: Server) -> None:
    admin_id, admin_key = _admin_key(server)
    clipboard = ["clipboard-read", "clipboard-write"]
    with guarded_page(browser, "admin-keys", permissions=clipboard) as (page, _), \
            httpx.Client(base_url=server.base, timeout=30) as http:
        _sign_in(page, server, admin_key)
        _ready(page)
        assert "(your key)" in page.inner_text(f"tr[data-key='{admin_id}']")
        key = _create_key(page, "Dr Vestergaard")
        key_id = key.split("_")[1]
        assert key.startswith(f"jak_{key_id}_")
        warning = page.inner_text("[data-testid=new-key-warning]")
        assert "shown once" in warning and "cannot be shown again" in warning
        page.click("[data-testid=copy-key]")
        page.wait_for_selector("[data-testid=copy-status]:has-text('Copied')", timeout=TIMEOUT_MS)
        assert page.evaluate("navigator.clipboard.readText()") == key
        row = f"tr[data-key='{key_id}']"
        page.wait_for_selector(row, timeout=TIMEOUT_MS)
        assert "Dr Vestergaard" in page.inner_text(row) and "clinician" in page.inner_text(row)
        page.screenshot(path=str(artifact("admin-new-key-1280.png")))

        assert http.get("/api/sessions", headers=bearer(key)).status_code == 200  # the key works
        assert http.get("/api/keys", headers=bearer(key)).status_code == 403  # as a clinician's

        page.reload()  # shown once: not after a reload, nowhere in the page or its storage
        _ready(page)
        assert page.is_hidden("[data-testid=new-key]")
        assert page.input_value("[data-testid=new-key-secret]") == ""
        secret = key.split("_", 2)[2]
        assert secret not in page.content()
        assert secret not in page.evaluate("JSON.stringify({...sessionStorage, ...localStorage})")

        page.click(f"{row} [data-testid=revoke-key]")
        assert "Dr Vestergaard" in page.inner_text("[data-testid=confirm-text]")
        _confirm(page)
        page.wait_for_selector(row, state="detached", timeout=TIMEOUT_MS)  # revoked keys are hidden
        page.check("[data-testid=show-revoked]")
        assert page.get_attribute(row, "data-state") == "revoked"
        assert http.get("/api/sessions", headers=bearer(key)).status_code == 401  # revoked: refused

        page.wait_for_selector("[data-testid=audit-row][data-action=revoke_key]", timeout=TIMEOUT_MS)
        actions = _audit_actions(page)
        assert actions.index("revoke_key") < actions.index("create_key")  # newest first
        created = page.inner_text("[data-testid=audit-row][data-action=create_key]")
        assert "IT desk" in created and key_id in created  # who (by the key's name) and which key
        assert secret not in page.content()
        assert server.store.list_audit(action="create_key").items[0].actor == f"key:{admin_id}"


def test_an_admin_lists_and_revokes_a_patient_link(browser: Any, server: Server) -> None:
    _, admin_key = _admin_key(server)
    clinician = server.store.create_api_key(name="Dr Holm", role=Role.CLINICIAN)[1]
    with guarded_page(browser, "admin-invites") as (page, _), \
            httpx.Client(base_url=server.base, timeout=30) as http:
        sid = http.post("/api/sessions", headers=bearer(clinician),
                        json={"subject": "P-admin-7", "exercise": "squat", "consent": CONSENT}).json()["id"]
        made = http.post(f"/api/sessions/{sid}/invites", headers=bearer(clinician), json={"ttl_s": 600})
        assert made.status_code == 201, made.text
        invite_id = made.json()["invite_id"]
        _sign_in(page, server, admin_key)
        _ready(page)
        row = f"tr[data-invite='{invite_id}']"
        assert page.get_attribute(row, "data-state") == "active"
        text = page.inner_text(row)
        assert "P-admin-7" in text and "squat" in text and made.json()["token"] not in page.content()
        page.click(f"{row} [data-testid=revoke-invite]")
        _confirm(page)
        page.wait_for_selector(f"{row}[data-state=revoked]", timeout=TIMEOUT_MS)
        listed = http.get(f"/api/sessions/{sid}/invites", headers=bearer(clinician)).json()
        assert [(i["invite_id"], i["state"]) for i in listed] == [(invite_id, "revoked")]
        page.wait_for_selector("[data-testid=audit-row][data-action=revoke_invite]", timeout=TIMEOUT_MS)
        actions = _audit_actions(page)
        assert {"invite", "list_all_invites", "revoke_invite"} <= set(actions), actions


def test_the_audit_log_is_read_page_by_page_newest_first(browser: Any, server: Server) -> None:
    _, admin_key = _admin_key(server, FIRST_KEY_NAME)
    for n in range(40):
        server.store.audit(actor="test", action=f"filler_{n:02d}")
    with guarded_page(browser, "admin-audit") as (page, _):
        _sign_in(page, server, admin_key)
        _ready(page)
        assert "first-admin-key.txt" in page.inner_text("[data-testid=first-key-note]")  # replace it
        first = _audit_actions(page)
        assert len(first) == 25 and first.index("filler_39") < first.index("filler_38")  # newest first
        # the page's own listings (keys, links) are audited too and may land after its audit read,
        # so its count lies between the fillers plus its first listing and what the store holds now
        count = page.inner_text("[data-testid=audit-count]")
        match = re.fullmatch(r"Entries 1–25 of (\d+), newest first\.", count)
        assert match is not None, count
        assert 41 <= int(match.group(1)) <= server.store.list_audit(limit=1).total, count
        assert page.is_disabled("[data-testid=audit-newer]")
        page.click("[data-testid=audit-older]")
        page.wait_for_selector("[data-testid=audit-count]:has-text('Entries 26–')", timeout=TIMEOUT_MS)
        second = _audit_actions(page)
        later = page.inner_text("[data-testid=audit-count]")
        match = re.fullmatch(r"Entries 26–\d+ of (\d+), newest first\.", later)
        assert match is not None, later
        assert len(second) == int(match.group(1)) - 25 and "filler_39" not in second, later
        assert second[-1] == "filler_00" and page.is_disabled("[data-testid=audit-older]")
        page.click("[data-testid=audit-newer]")
        page.wait_for_selector("[data-testid=audit-count]:has-text('Entries 1–25')", timeout=TIMEOUT_MS)


def test_a_non_admin_key_is_refused_in_plain_words(browser: Any, server: Server) -> None:
    clinician = server.store.create_api_key(name="Dr Lund", role=Role.CLINICIAN)[1]
    _, admin_key = _admin_key(server)
    with guarded_page(browser, "admin-refused") as (page, _):
        _sign_in(page, server, clinician)
        page.wait_for_selector("[data-testid=refused]:not([hidden])", timeout=TIMEOUT_MS)
        text = page.inner_text("[data-testid=refused]")
        assert "clinician key" in text and "needs an admin key" in text, text
        assert page.is_hidden("#main")
        assert page.query_selector_all("[data-testid=key-row]") == []
        page.click("[data-testid=other-key]")  # and another key may be tried at once
        page.wait_for_selector("[data-testid=key-dialog][open]", timeout=TIMEOUT_MS)
        page.fill("[data-testid=key-input]", admin_key)
        page.click("[data-testid=key-submit]")
        _ready(page)
        assert page.is_hidden("[data-testid=refused]") and page.is_visible("[data-testid=key-table]")
        assert page.is_hidden("[data-testid=first-key-note]")  # a personal admin key


@pytest.mark.parametrize("size", [(1280, 720), (390, 844)])
def test_the_admin_page_fits_the_screen(browser: Any, server: Server, size: tuple[int, int]) -> None:
    _, admin_key = _admin_key(server)
    with guarded_page(browser, f"admin-layout-{size[0]}", viewport=size) as (page, guard):
        _sign_in(page, server, admin_key)
        _ready(page)
        _create_key(page, "kiosk in the hall with a long name", role="device")
        page.wait_for_selector("[data-testid=audit-row][data-action=create_key]", timeout=TIMEOUT_MS)
        assert page.evaluate("document.documentElement.scrollWidth <= window.innerWidth + 1")
        page.eval_on_selector("[data-testid=create]", "el => el.scrollIntoView()")
        problems = layout_problems(page, ["[data-testid=new-key-warning]", "[data-testid=new-key-secret]",
                                          "[data-testid=copy-key]", "[data-testid=hide-key]"])
        assert not problems, problems
        page.screenshot(path=str(artifact(f"admin-create-{size[0]}.png")))
        for first_row, parts in (
                ("[data-testid=key-row]:last-child",
                 ["td:nth-child(1)", "td:nth-child(3)", "[data-testid=revoke-key]"]),
                ("[data-testid=audit-row]:first-child",
                 ["td:nth-child(1)", "td:nth-child(2)", "td:nth-child(5)"])):
            page.eval_on_selector(first_row, "el => el.scrollIntoView({block: 'center'})")
            problems = layout_problems(page, [f"{first_row} {p}" for p in parts])
            assert not problems, problems
        page.screenshot(path=str(artifact(f"admin-tables-{size[0]}.png")), full_page=True)
        errors = [c for c in guard.console if c.startswith(("error", "pageerror"))
                  and "status of 401" not in c]  # the first /api/whoami, before the key is given
        assert not errors, errors
