"""The dashboard: GET / answers the page (api/static/index.html); its script and style are served from
/dashboard/ (api/static/). Everything is local: the page loads nothing from elsewhere (its Content
Security Policy allows this origin only) and talks to the API's own endpoints under /api/v1."""
from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

STATIC_DIR = Path(__file__).resolve().parent.parent / "static"  # package data (pyproject.toml)
STATIC_PATH = "/dashboard"
PAGE_HEADERS = {
    "Content-Security-Policy": "default-src 'self'; img-src 'self' data:; object-src 'none'; base-uri 'self'; "
                               "form-action 'none'; frame-ancestors 'none'",
    "Cache-Control": "no-cache",
    "X-Content-Type-Options": "nosniff",
}

router = APIRouter(include_in_schema=False)


@router.get("/")
async def dashboard_page() -> FileResponse:
    return FileResponse(STATIC_DIR / "index.html", media_type="text/html; charset=utf-8", headers=PAGE_HEADERS)


def static_files() -> StaticFiles:
    """The page's script and style (a missing folder, an install without the package data, fails at start)."""
    return StaticFiles(directory=STATIC_DIR)
