"""``GET /health``: liveness, the worker's and the source's state, the streams (no patient data)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from service.logs import redact_text
from service.server.runtime import RuntimeDep
from service.source_spec import NO_SOURCE

__all__ = ["router"]

router = APIRouter(tags=["service"])


@router.get("/health")
def health(rt: RuntimeDep) -> dict[str, Any]:
    """Liveness, worker and source state (no patient data)."""
    sup = rt.supervisor
    h = None if sup is None else sup.health()
    report = None if h is None else h.report
    source = None if report is None or report.source is None else report.source
    api_only = sup is None and NO_SOURCE in (rt.source.source, rt.settings.source)  # no worker to ask
    ok = api_only or (h is not None and h.state.value in ("running", "ended"))
    shared = {"bus": rt.bus.health()} if rt.bus.shared else {}  # --redis: is it answering (no secrets)
    return shared | {
        "status": "ok" if ok else "degraded",
        "worker": None if h is None else {"state": h.state.value, "restarts": h.restarts,
                                          "last_error": redact_text(h.last_error), "pid": h.pid},
        "source": None if source is None else {
            "state": source.state.value, "last_error": redact_text(source.last_error),
            "since_last_frame_s": source.since_last_frame},
        "streams": {sid: {"frames": s.frames_in, "clients": len(s.broadcaster.subscribers)}
                    for sid, s in rt.streams.items()},
    }
