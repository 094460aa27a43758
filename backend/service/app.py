"""The FastAPI application: `create_app(settings)` wires the routers to the resources that
the lifespan opens once (database, agent, episode workers, viewer) and closes at shutdown."""

from __future__ import annotations

from collections.abc import Callable
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles
from fastapi_offline import FastAPIOffline

from backend.service.resources import Services, close_services, open_services
from backend.service.routers import episodes, health, pages, predict, skills, viewer
from backend.service.security import BodySizeLimit, SecurityHeaders
from backend.service.settings import Settings
from db import DatabaseError
from model.agent import NOT_UNICODE

FRONTEND = Path(__file__).resolve().parents[2] / "frontend"  # backend/service/ -> the repository


def create_app(
    settings: Settings | None = None, on_ready: Callable[[Services], None] | None = None, agents=None
) -> FastAPI:
    """`agents`: {name: Agent} already loaded (else the lifespan loads those `settings` names)."""
    settings = settings or Settings.from_env()
    settings.validate()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        app.state.services = open_services(settings, agents)
        if on_ready is not None:
            on_ready(app.state.services)
        try:
            yield
        finally:
            close_services(app.state.services)

    # Swagger UI and ReDoc from the assets fastapi-offline installs, never a CDN: /docs and /redoc
    # render on a machine without a network, as the lab machines are.
    app = FastAPIOffline(
        title="Ex-PerAct workbench",
        version="0.1.0",
        lifespan=lifespan,
        favicon_url="/favicon.ico",
        static_url="/static-docs",
        description="Skill codes of a language-conditioned manipulation agent: predict, live "
        "episodes, word clouds, 3D viewer. See docs/api.md.\n\n"
        "[Back to the dashboard](/) · [Live](/live) · [Episodes](/history)",
    )
    app.state.settings = settings
    app.add_middleware(BodySizeLimit, max_bytes=settings.max_body_bytes)
    app.add_middleware(SecurityHeaders)  # outermost: the 413 above carries them too

    @app.exception_handler(DatabaseError)
    async def database_error(request: Request, exc: DatabaseError):
        return JSONResponse(status_code=503, content={"detail": f"database unavailable: {exc}"})

    @app.exception_handler(RequestValidationError)
    async def invalid_request(request: Request, exc: RequestValidationError):
        return JSONResponse(status_code=422, content={"detail": [_validation_error(e) for e in exc.errors()]})

    for module in (health, predict, episodes, skills, viewer, pages):
        app.include_router(module.router)
    app.mount("/static", StaticFiles(directory=FRONTEND), name="static")
    return app


def _validation_error(error: dict) -> dict:
    """One pydantic error as the client sees it: where and what, never the rejected value itself
    (it may be a script, a lone surrogate or a 5,000-character paste); a location's names are made
    printable so the answer can always be written."""
    message = str(error.get("msg", "invalid value")).removeprefix("Value error, ")
    if error.get("type") == "string_unicode":  # pydantic's words for a lone surrogate read as a parser's
        message = NOT_UNICODE
    loc = [
        part if isinstance(part, int) else str(part).encode("utf-8", "backslashreplace").decode("utf-8")[:80]
        for part in error.get("loc", ())
    ]
    return {
        "loc": loc,
        "msg": message.encode("utf-8", "backslashreplace").decode("utf-8"),
        "type": error.get("type", "value_error"),
    }
