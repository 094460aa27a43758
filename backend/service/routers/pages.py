"""The dashboard's pages (static HTML from frontend/; the data comes from the API)."""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, Request
from fastapi.responses import FileResponse, RedirectResponse

router = APIRouter(include_in_schema=False)
FRONTEND = Path(__file__).resolve().parents[3] / "frontend"  # backend/service/routers/ -> the repository


@router.get("/")
def skills_page() -> FileResponse:
    return FileResponse(FRONTEND / "skills.html")


@router.get("/live")
def live_page() -> FileResponse:
    return FileResponse(FRONTEND / "live.html")


def wants_page(request: Request) -> bool:
    """A browser's navigation asks for HTML; the pages' own fetches and API clients ask for JSON or
    anything (`*/*`). /episodes answers the first with the Episodes page, the rest with the list."""
    return "text/html" in request.headers.get("accept", "")


def episodes_page() -> FileResponse:
    return FileResponse(FRONTEND / "episodes.html")


@router.get("/history")
def history(request: Request) -> RedirectResponse:
    """The Episodes page's old address, kept for links made before it moved to /episodes."""
    query = request.url.query
    return RedirectResponse("/episodes" + (f"?{query}" if query else ""), status_code=308)


@router.get("/favicon.ico")
def favicon() -> FileResponse:
    return FileResponse(FRONTEND / "favicon.svg", media_type="image/svg+xml")
