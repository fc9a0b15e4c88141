"""``GET /api/report``: what a printed report needs besides the session (no patient data).

The kiosk's one-page report (``ui/static/js/report.js``) heads the page with the clinic's name
(the ``clinic_name`` setting, ``--clinic-name`` / ``JOINTANGLES_CLINIC_NAME``; null when not
set) and prints the running software's version in its footer. Any valid key may read it.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter

from service.server.access import Access, requires
from service.server.runtime import RuntimeDep
from service.store.provenance import software_version

__all__ = ["router"]

router = APIRouter(tags=["service"])


@router.get("/api/report")
def report_info(rt: RuntimeDep, _: Annotated[Access, requires(None)]) -> dict[str, Any]:
    """The clinic's name (null when not set) and the software's name and version."""
    return {"clinic_name": rt.settings.clinic_name,
            "software": {"name": "jointangles", "version": software_version()}}
