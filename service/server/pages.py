"""The browser screens: HTML pages, their scripts and the vendored browser libraries.

Everything a page loads comes from this app (the kiosk may be offline; nothing from a CDN):

- ``/``, ``/live``, ``/kiosk``, ``/sessions``, ``/admin``: the pages (``service/server/ui/pages/*.html``;
  ``/admin``: keys, invites and the audit log for the clinic's IT person, with an admin key);
- ``/favicon.ico``: a redirect to ``/static/favicon.svg`` (every page links it; browsers that ask
  for the old name anyway get it rather than a 404);
- ``/static/...``: our CSS and JavaScript modules (``service/server/ui/static``);
- ``/vendor/<name>/...``: the built files of the npm packages in ``service/server/ui/package.json``
  (installed by ``scripts/setup`` with ``npm ci`` into ``service/server/ui/node_modules``, never
  committed). ``VENDORED`` names the folder served for each; nothing else of node_modules is.
- ``GET /api/whoami``: the caller's role, so a page knows whether to ask for a key;
- ``/docs``: Swagger UI from the app's own copy (``swagger-ui-dist``, vendored like the others),
  under the pages' policy plus the hash of its one inline script (ReDoc and the CDN copy are off).

``router`` holds the routes; ``serve_files(app)`` adds what a router cannot carry: the static
mounts and the middleware that sets the security headers on everything but the API.

Pages carry no patient data: they fetch it with the user's key (REST) or a ticket (WebSocket).
A Content-Security-Policy of ``'self'`` only keeps a page from loading anything elsewhere.
"""

from __future__ import annotations

import base64
import hashlib
import mimetypes
import re
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, FastAPI, HTTPException, Request, Response
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import FileResponse, HTMLResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles

from service.server.access import Access, requires
from service.server.runtime import RuntimeDep

__all__ = ["PAGES", "VENDORED", "WEB", "router", "serve_files", "vendor_missing"]

WEB = Path(__file__).with_name("ui")
PAGES = ("live", "kiosk", "sessions", "admin")
#: URL name -> (npm package, folder of it that is served, its licence file)
VENDORED: dict[str, tuple[str, str, str]] = {
    "mediapipe-pose": ("@mediapipe/pose", "", "README.md"),  # Apache-2.0 (package.json "license")
    "uplot": ("uplot", "dist", "LICENSE"),  # MIT
    "msgpack": ("@msgpack/msgpack", "dist.esm", "LICENSE"),  # ISC
    "swagger-ui-dist": ("swagger-ui-dist", "", "LICENSE"),  # Apache-2.0; /docs
}

# The WASM needs 'wasm-unsafe-eval'; MediaPipe's Emscripten loader also evaluates code it fetched
# from us ('unsafe-eval'). 'self' covers same-origin ws:/wss: in current browsers.
CSP = ("default-src 'self'; script-src 'self' 'wasm-unsafe-eval' 'unsafe-eval'; "
       "style-src 'self' 'unsafe-inline'; img-src 'self' blob: data:; media-src 'self' blob: mediastream:; "
       "connect-src 'self'; worker-src 'self' blob:; frame-ancestors 'none'; base-uri 'none'; "
       "form-action 'self'")
_HEADERS = {"Content-Security-Policy": CSP, "X-Content-Type-Options": "nosniff",
            "Referrer-Policy": "no-referrer", "Permissions-Policy": "camera=(self), microphone=()"}

mimetypes.add_type("text/javascript", ".mjs")
mimetypes.add_type("text/javascript", ".js")
mimetypes.add_type("application/wasm", ".wasm")


def _vendor_dir(name: str) -> Path:
    package, sub, _ = VENDORED[name]
    return WEB / "node_modules" / package / sub


def vendor_missing() -> list[str]:
    """The vendored packages that are not installed (``scripts/setup`` installs them)."""
    return [VENDORED[n][0] for n in VENDORED if not _vendor_dir(n).is_dir()]


router = APIRouter()


@router.get("/", include_in_schema=False)
def index() -> FileResponse:
    return FileResponse(WEB / "pages" / "index.html")


@router.get("/favicon.ico", include_in_schema=False)
def favicon() -> RedirectResponse:
    """The icon is an SVG (``static/favicon.svg``, linked from every page); this answers the
    browsers that ask for ``/favicon.ico`` regardless."""
    return RedirectResponse("/static/favicon.svg", status_code=302)


@router.get("/docs", include_in_schema=False)
def docs(request: Request) -> HTMLResponse:
    """Swagger UI for the OpenAPI schema, every file of it from /vendor/swagger-ui-dist/."""
    if "swagger-ui-dist" in vendor_missing():
        raise HTTPException(503, "the browser library swagger-ui-dist is not installed; run scripts/setup "
                                 "(it runs npm ci in service/server/ui)")
    base = "/vendor/swagger-ui-dist"
    page = get_swagger_ui_html(
        openapi_url=request.app.openapi_url, title=f"{request.app.title} API",
        swagger_js_url=f"{base}/swagger-ui-bundle.js", swagger_css_url=f"{base}/swagger-ui.css",
        swagger_favicon_url=f"{base}/favicon-32x32.png",
        swagger_ui_parameters={"validatorUrl": None})  # no badge fetched from validator.swagger.io
    html = bytes(page.body).decode()
    hashes = " ".join(f"'sha256-{base64.b64encode(hashlib.sha256(m.encode()).digest()).decode()}'"
                      for m in re.findall(r"<script>(.*?)</script>", html, flags=re.S))
    policy = CSP.replace("script-src 'self'", f"script-src 'self' {hashes}", 1)
    return HTMLResponse(html, headers={"Content-Security-Policy": policy, "Cache-Control": "no-cache"})


@router.get("/api/whoami", tags=["auth"])
def whoami(rt: RuntimeDep, access: Annotated[Access, requires("write_sessions")]) -> dict[str, Any]:
    """The caller's role (a page asks for a key when this answers 401)."""
    return {"role": access.role, "actor": access.actor, "auth": not rt.settings.no_auth,
            "vendor_missing": vendor_missing()}


def serve_files(app: FastAPI) -> None:
    """Mount ``/static`` and ``/vendor/*`` on ``app`` and add the security-header middleware."""

    @app.middleware("http")
    async def security_headers(request: Request, call_next: Any) -> Response:
        response: Response = await call_next(request)
        path = request.url.path
        if not path.startswith(("/api/", "/ws/", "/metrics", "/health", "/openapi")):  # /docs: its own CSP
            for k, v in _HEADERS.items():
                response.headers.setdefault(k, v)
        return response

    app.mount("/static", StaticFiles(directory=WEB / "static"), name="static")
    for name in VENDORED:
        folder = _vendor_dir(name)
        if folder.is_dir():
            app.mount(f"/vendor/{name}", StaticFiles(directory=folder), name=f"vendor-{name}")
        else:
            app.add_api_route(f"/vendor/{name}/{{rest:path}}", _not_installed(name), methods=["GET"],
                              include_in_schema=False)


def _page_handler(page: str) -> Any:
    def handler() -> FileResponse:
        return FileResponse(WEB / "pages" / f"{page}.html", headers={"Cache-Control": "no-cache"})
    handler.__name__ = f"page_{page}"
    return handler


def _redirect(page: str) -> Any:
    def handler() -> RedirectResponse:
        return RedirectResponse(f"/{page}")
    handler.__name__ = f"redirect_{page}"
    return handler


def _not_installed(name: str) -> Any:
    def handler(rest: str) -> None:
        raise HTTPException(503, f"the browser library {VENDORED[name][0]} is not installed; "
                                 "run scripts/setup (it runs npm ci in service/server/ui)")
    handler.__name__ = f"vendor_missing_{name.replace('-', '_')}"
    return handler


for _page in PAGES:
    router.add_api_route(f"/{_page}", _page_handler(_page), methods=["GET"], include_in_schema=False)
    router.add_api_route(f"/{_page}.html", _redirect(_page), methods=["GET"], include_in_schema=False)
