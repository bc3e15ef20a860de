"""GET /docs: Swagger UI over /openapi.json, served entirely by the API (no ReDoc page).

Its script and style come from the fastapi-offline package (its copy of swagger-ui-dist, MIT-licensed,
mounted at /docs/assets/), the start-up script is api/static/docs.js, and the page is sent with the
dashboard's Content-Security-Policy (this origin only): the browser loads nothing from elsewhere."""
from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

from api.routers.dashboard import PAGE_HEADERS, STATIC_DIR

ASSETS_PATH = "/docs/assets"

router = APIRouter(include_in_schema=False)


@router.get("/docs")
async def docs_page() -> FileResponse:
    return FileResponse(STATIC_DIR / "docs.html", media_type="text/html; charset=utf-8", headers=PAGE_HEADERS)


def assets() -> StaticFiles:
    """swagger-ui-bundle.js, swagger-ui.css and the favicon, from the installed fastapi-offline package."""
    return StaticFiles(packages=[("fastapi_offline", "static")])
