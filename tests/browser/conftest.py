"""Real headless Chromium (Debian's) driven by Playwright against the app on a loopback port.

- The browser is ``/usr/bin/chromium`` (or ``$JOINTANGLES_CHROMIUM``); Playwright never
  downloads one. Missing: a failure in CI (``CI=true``), a skip with the reason elsewhere.
- Every browser keeps to loopback: ``--host-resolver-rules`` resolves every other name to
  nothing (no DNS query leaves the machine), background services are off, and each page's
  requests are routed through ``LoopbackGuard``, which aborts and records anything that is
  not 127.0.0.1; a test fails if any such request was attempted.
- Screenshots and traces go to ``test-artifacts/browser/``.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import pytest

from service.capture.worker import WorkerConfig
from service.server.app import create_app
from service.server.settings import Settings
from service.store import SqliteStore
from tests.browser.chromium import (
    DEMO_CLIP,
    LOOPBACK_FLAGS,
    chromium_executable,
    chromium_pids,
    fake_camera_flags,
    outside_sockets,
    y4m_from_video,
)
from tests.service.serving import free_port, running

ROOT = Path(__file__).resolve().parents[2]
ARTIFACTS = ROOT / "test-artifacts" / "browser"
_count = itertools.count()

def _require_browser() -> str:
    path = chromium_executable()
    if path is None:
        message = ("Chromium is not installed (expected /usr/bin/chromium, Debian package 'chromium'); "
                   "install it with `apt-get install chromium`, or "
                   "`JOINTANGLES_INSTALL_BROWSER=1 scripts/setup`")
        if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
            pytest.fail(message)
        pytest.skip(message)
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        pytest.fail("playwright is not installed: run scripts/setup")
    return path


class SocketWatch:
    """Samples, every 0.2 s, the peers of every Chromium process's sockets (``/proc``) and keeps
    those that are not loopback: a connection or DNS query that left the machine."""

    def __init__(self) -> None:
        self.seen: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="chromium-socket-watch", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(0.2):
            for peer in sorted(outside_sockets(chromium_pids())):
                if peer not in self.seen:
                    self.seen.append(peer)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)


@pytest.fixture(scope="session")
def socket_watch() -> Iterator[SocketWatch]:
    watch = SocketWatch()
    yield watch
    watch.close()


@pytest.fixture(autouse=True)
def stays_on_loopback(socket_watch: SocketWatch) -> Iterator[None]:
    """Every browser test fails if Chromium held a socket to anything but loopback meanwhile."""
    before = len(socket_watch.seen)
    yield
    time.sleep(0.25)  # one more sample
    new = socket_watch.seen[before:]
    assert not new, f"Chromium connected beyond loopback: {new}"


@pytest.fixture(scope="session")
def playwright_session() -> Iterator[Any]:
    _require_browser()
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        yield p


def launch(playwright: Any, *extra_args: str) -> Any:
    """A fresh headless Chromium (its own temporary profile) with the loopback flags."""
    return playwright.chromium.launch(executable_path=_require_browser(), headless=True,
                                      args=[*LOOPBACK_FLAGS, *extra_args])


@pytest.fixture(scope="session")
def browser(playwright_session: Any) -> Iterator[Any]:
    b = launch(playwright_session)
    yield b
    b.close()


@dataclass
class LoopbackGuard:
    """Aborts and records every request of a context that is not for 127.0.0.1."""

    outside: list[str] = field(default_factory=list)
    console: list[str] = field(default_factory=list)

    def route(self, route: Any) -> None:
        url = route.request.url
        host = urlsplit(url).hostname
        if url.startswith(("data:", "blob:")) or host in ("127.0.0.1", None):
            route.continue_()
        else:
            self.outside.append(url)
            route.abort()

    def check(self) -> None:
        assert not self.outside, f"requests tried to leave the machine: {self.outside}"


@contextmanager
def guarded_page(browser: Any, name: str, *, viewport: tuple[int, int] = (1280, 720),
                 permissions: list[str] | None = None) -> Iterator[tuple[Any, LoopbackGuard]]:
    """A page in a fresh context whose requests stay on loopback; screenshot on failure."""
    guard = LoopbackGuard()
    context = browser.new_context(viewport={"width": viewport[0], "height": viewport[1]},
                                  permissions=permissions or [])
    context.route("**/*", guard.route)
    page = context.new_page()
    page.on("console", lambda m: guard.console.append(f"{m.type}: {m.text}"))
    page.on("pageerror", lambda e: guard.console.append(f"pageerror: {e} {e.stack}"))
    try:
        yield page, guard
        guard.check()
    except BaseException:
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        with contextlib.suppress(Exception):  # the screenshot is a courtesy; keep the real error
            page.screenshot(path=str(ARTIFACTS / f"{name}-failed.png"))
        print("browser console:\n" + "\n".join(guard.console[-50:]))
        raise
    finally:
        context.close()


@dataclass(frozen=True)
class Server:
    base: str  # http://127.0.0.1:<port>
    app: Any
    store: SqliteStore

    @property
    def runtime(self) -> Any:
        return self.app.state.runtime


ServeFn = Callable[..., Any]


@pytest.fixture
def serve(tmp_path: Path) -> Iterator[ServeFn]:
    """``with serve(source, **settings) as server:`` the app under uvicorn on a free loopback port."""
    stores: list[SqliteStore] = []

    @contextmanager
    def _serve(source: WorkerConfig, **settings: Any) -> Iterator[Server]:
        port = free_port()
        store = SqliteStore(tmp_path / f"data{len(stores)}")
        stores.append(store)
        app = create_app(settings=Settings(port=port, instance=f"b{os.getpid()}-{next(_count)}", **settings),
                         store=store, source=source)
        with running(app, port=port):
            yield Server(base=f"http://127.0.0.1:{port}", app=app, store=store)

    yield _serve
    for s in stores:
        s.close()


def replay(recording: Path, *, speed: float = 1.0, loop: bool = True,
           table: str = "soma_gemx") -> WorkerConfig:
    return WorkerConfig(source=f"replay:{recording}", table=table, replay_speed=speed, loop=loop)


def artifact(name: str) -> Path:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    return ARTIFACTS / name


def temp_dir() -> Path:
    return Path(tempfile.mkdtemp(prefix="jointangles-browser-"))



@pytest.fixture(scope="session")
def camera_browser(playwright_session: Any, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    """Chromium whose camera is the bundled walking clip (Chromium's fake capture device)."""
    clip = y4m_from_video(DEMO_CLIP, tmp_path_factory.mktemp("camera") / "demo_walk.y4m")
    b = launch(playwright_session, *fake_camera_flags(clip))
    yield b
    b.close()


@dataclass
class SocketLog:
    """What a page sent and received on its WebSockets (Playwright's view of the wire)."""

    urls: list[str] = field(default_factory=list)
    sent: list[bytes | str] = field(default_factory=list)
    received: list[bytes | str] = field(default_factory=list)

    def attach(self, page: Any) -> None:
        def on_socket(ws: Any) -> None:
            self.urls.append(ws.url)
            ws.on("framesent", lambda payload: self.sent.append(payload))
            ws.on("framereceived", lambda payload: self.received.append(payload))
        page.on("websocket", on_socket)
