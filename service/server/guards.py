"""What every request passes before any route: its ``Host`` and, without keys, where it came from.

- **Host** (``TrustedHostMiddleware``): only the names in ``Settings.allowed_hosts`` (loopback's,
  the public URL's, ``allowed_origins``'), any port. A page on another site that re-points its
  own name at this service (DNS rebinding) sends its own name as ``Host`` and gets 400.
- **``--no-auth``** (no key is asked, every caller acts as admin): a state-changing request
  (anything but GET, HEAD, OPTIONS) from a browser must prove it comes from the service's own
  pages, so that a form or a ``fetch`` on another site cannot act as admin. Accepted: the pages'
  header ``X-Jointangles-Client`` (a custom header: a cross-site page cannot send it without a
  CORS preflight, which this service never grants), ``Sec-Fetch-Site: same-origin`` or an
  ``Origin`` in ``Settings.origins``. Refused with 403: any other ``Origin`` (``null`` included) or
  ``Sec-Fetch-Site``, and a form's content type without an ``Origin`` (a browser too old to send
  one). A client that is not a browser (no ``Origin``, no ``Sec-Fetch-Site``, no form body: the
  CLI, tests, curl with JSON) passes, as it does on the WebSocket Origin check
  (``access.origin_allowed``); it cannot be driven by another site.
"""

from __future__ import annotations

from fastapi import FastAPI
from starlette.datastructures import Headers
from starlette.middleware.trustedhost import TrustedHostMiddleware
from starlette.responses import JSONResponse
from starlette.types import ASGIApp, Receive, Scope, Send

from service.server.settings import Settings

__all__ = ["CLIENT_HEADER", "NoAuthRequestGuard", "install"]

#: The header the pages send on every request (service/server/ui/static/js/api.js).
CLIENT_HEADER = "X-Jointangles-Client"
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
#: The content types an HTML form can send (and a cross-site fetch without a preflight).
FORM_TYPES = ("application/x-www-form-urlencoded", "multipart/form-data", "text/plain")


def install(app: FastAPI, settings: Settings) -> None:
    """Add the guards to ``app``; the Host check is outermost, so a foreign name reaches nothing."""
    if settings.no_auth:
        app.add_middleware(NoAuthRequestGuard, origins=settings.origins)
    app.add_middleware(TrustedHostMiddleware, allowed_hosts=list(settings.allowed_hosts), www_redirect=False)


class NoAuthRequestGuard:
    """Without keys: a browser's state-changing request only from the service's own pages (module doc)."""

    def __init__(self, app: ASGIApp, origins: tuple[str, ...]) -> None:
        self.app = app
        self.origins = frozenset(origins)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and scope["method"] not in SAFE_METHODS:
            reason = self.refusal(Headers(scope=scope))
            if reason is not None:
                await JSONResponse({"detail": reason}, status_code=403)(scope, receive, send)
                return
        await self.app(scope, receive, send)

    def refusal(self, headers: Headers) -> str | None:
        """Why this request is refused, or None."""
        origin, site = headers.get("origin"), headers.get("sec-fetch-site")
        if headers.get(CLIENT_HEADER) or site == "same-origin" or origin in self.origins:
            return None
        if origin is not None or site is not None:
            return (f"--no-auth: a browser request from another site (Origin {origin or 'none'}) may not "
                    f"change anything; the service's own pages send {CLIENT_HEADER}")
        content_type = headers.get("content-type", "").split(";")[0].strip().lower()
        if content_type in FORM_TYPES:
            return (f"--no-auth: a form body without an Origin may not change anything; send "
                    f"{CLIENT_HEADER} (the service's own pages do)")
        return None
