"""Dependencies shared by the routers."""

from __future__ import annotations

from fastapi import Request

from backend.service.resources import Services


def services(request: Request) -> Services:
    return request.app.state.services
