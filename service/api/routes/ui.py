"""The operator's dashboard: ``GET /ui`` serves its page, ``/ui/static/`` its script and style sheet.

The static files need no key (they hold no data); everything the page shows comes from the /v1 routes,
with the key the operator enters once (kept in the browser's sessionStorage, sent as ``X-API-Key``), and
from the push channel opened with a single-use ticket. Nothing is fetched from the internet: the page
draws its pictures and charts itself (SVG and canvas), with no library and no build step.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, FastAPI
from fastapi.responses import FileResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles

#: The page's files (shipped inside the package).
STATIC_DIR = Path(__file__).resolve().parents[1] / "static"

#: Only this origin's script, style and connections; no framing by other sites; no referrer sent.
SECURITY_HEADERS = {
    "Content-Security-Policy": (
        "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
        "connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; form-action 'none'"
    ),
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "Cache-Control": "no-cache",
}

router = APIRouter(tags=["dashboard"], include_in_schema=False)


@router.get("/ui")
async def dashboard_page() -> FileResponse:
    """The dashboard's page."""
    return FileResponse(STATIC_DIR / "index.html", media_type="text/html", headers=SECURITY_HEADERS)


@router.get("/ui/")
async def dashboard_slash() -> RedirectResponse:
    """``/ui/`` is ``/ui``."""
    return RedirectResponse("/ui")


def mount_static(app: FastAPI) -> None:
    """Serve the page's script and style sheet under ``/ui/static/``."""
    app.mount("/ui/static", StaticFiles(directory=STATIC_DIR), name="dashboard-static")
