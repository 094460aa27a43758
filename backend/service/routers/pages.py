"""The dashboard's pages (static HTML from frontend/; the data comes from the API)."""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import FileResponse

router = APIRouter(include_in_schema=False)
FRONTEND = Path(__file__).resolve().parents[3] / "frontend"  # backend/service/routers/ -> the repository


@router.get("/")
def skills_page() -> FileResponse:
    return FileResponse(FRONTEND / "skills.html")


@router.get("/live")
def live_page() -> FileResponse:
    return FileResponse(FRONTEND / "live.html")


@router.get("/history")
def episodes_page() -> FileResponse:
    return FileResponse(FRONTEND / "episodes.html")


@router.get("/favicon.ico")
def favicon() -> FileResponse:
    return FileResponse(FRONTEND / "favicon.svg", media_type="image/svg+xml")
