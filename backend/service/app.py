"""The FastAPI application: `create_app(settings)` wires the routers to the resources that
the lifespan opens once (database, agent, episode workers, viewer) and closes at shutdown."""

from __future__ import annotations

import math
from contextlib import asynccontextmanager
from typing import Callable
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles
from fastapi_offline import FastAPIOffline

from backend.service.routers import episodes, health, pages, predict, skills, viewer
from backend.service.resources import Services, close_services, open_services
from backend.service.security import BodySizeLimit
from backend.service.settings import Settings
from db import DatabaseError

FRONTEND = Path(__file__).resolve().parents[2] / "frontend"  # backend/service/ -> the repository


def create_app(settings: Settings | None = None, on_ready: Callable[[Services], None] | None = None,
               agents=None) -> FastAPI:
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
    app = FastAPIOffline(title="Ex-PerAct workbench", version="0.1.0", lifespan=lifespan,
                         favicon_url="/favicon.ico", static_url="/static-docs",
                         description="Skill codes of a language-conditioned manipulation agent: predict, live "
                                     "episodes, word clouds, 3D viewer. See docs/api.md.")
    app.state.settings = settings
    app.add_middleware(BodySizeLimit, max_bytes=settings.max_body_bytes)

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


ECHO_CHARS = 80  # how much of a rejected value a 422 repeats


def _validation_error(error: dict) -> dict:
    """One pydantic error as the client sees it: where, what, and the rejected value only when
    it is short and plain JSON (a NaN cannot be written back, a 5,000-character paste need not be)."""
    message = str(error.get("msg", "invalid value")).removeprefix("Value error, ")
    out = {"loc": list(error.get("loc", ())), "msg": message, "type": error.get("type", "value_error")}
    value = error.get("input")
    if isinstance(value, bool) or value is None:
        out["input"] = value
    elif isinstance(value, int):
        out["input"] = value if abs(value) < 2**63 else f"{str(value)[:20]}... ({len(str(value))} digits)"
    elif isinstance(value, float):
        out["input"] = value if math.isfinite(value) else str(value)
    elif isinstance(value, str):
        out["input"] = value if len(value) <= ECHO_CHARS else f"{value[:ECHO_CHARS]}... ({len(value)} characters)"
    return out

