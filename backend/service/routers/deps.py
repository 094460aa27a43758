"""Dependencies shared by the routers."""

from __future__ import annotations

from typing import Annotated

from fastapi import HTTPException, Query, Request

from backend.service.resources import ServedAgent, Services, UnknownAgentError
from backend.service.schemas import AGENT_NAME


def services(request: Request) -> Services:
    return request.app.state.services


# `?agent=NAME`: one of the server's agents (GET /agents); left out, the default one acts and
# the skill log's views count every run's uses.
AgentQuery = Annotated[str | None, Query(pattern=AGENT_NAME, description="an agent of GET /agents")]


def served(s: Services, name: str | None) -> ServedAgent:
    """The agent called `name` (None: the default), or a 422 that lists the known ones."""
    try:
        return s.served(name)
    except UnknownAgentError as exc:
        raise HTTPException(status_code=422, detail=str(exc)) from None


def runs(s: Services, name: str | None) -> tuple[int, ...] | None:
    """The runs whose uses count for `name` (None: every run's)."""
    return None if name is None else served(s, name).runs
