"""Model identity, service state (once, or as a stream the pages watch), and the task list."""

from __future__ import annotations

import asyncio
import json

from fastapi import APIRouter, Depends, Request, Response
from fastapi.responses import StreamingResponse

from backend.service.resources import Services
from backend.service.routers.deps import services
from backend.service.settings import model_info
from db import url_kind
from sim.tasks import TASK_NAMES, get_task

router = APIRouter(tags=["model"])
ACTIVITY_POLL_S = 1.0
# A stream ends after this and the browser reconnects (EventSource does, after `retry`): no
# connection outlives a server's shutdown by more than this.
ACTIVITY_STREAM_S = 30.0


def _queue(s: Services) -> dict:
    """This server's live-episode workers and waiting episodes, over all its agents."""
    return {
        "workers": sum(a.runner.workers for a in s.agents.values()),
        "queued": sum(a.runner.queued for a in s.agents.values()),
    }


@router.get("/health")
def health(response: Response, s: Services = Depends(services)) -> dict:
    """`model`: the default agent's; `agents`: every agent this server serves (GET /agents). A server
    whose lease a peer swept (it was silent too long) answers 503, status "lease_lost": it takes no
    more episodes, and a restart gives it a new lease."""
    lost = s.lease_lost.is_set()
    if lost:
        response.status_code = 503
    return {
        "status": "lease_lost" if lost else "ok",
        "model": model_info(s.default.agent),
        "agents": list(s.agents),
        **(
            {
                "detail": "a peer found this server silent past the limit and failed its episodes: it runs no more "
                "episodes; restart it"
            }
            if lost
            else {}
        ),
        "database": {"kind": url_kind(s.settings.db_url)},
        "viewer_url": s.viewer_url,
        "auth_required": bool(s.settings.api_token),
        **_queue(s),
    }


@router.get("/agents")
def agents(s: Services = Depends(services)) -> list[dict]:
    """The agents this server serves, the default first: each one's name (for `agent` in
    /episodes, /predict and the /skills views), model and live-episode queue."""
    return [
        {
            **served.info(),
            "default": served is s.default,
            "workers": served.runner.workers,
            "queued": served.runner.queued,
        }
        for served in s.agents.values()
    ]


@router.get("/events")
async def activity(request: Request, s: Services = Depends(services)) -> StreamingResponse:
    """Server-sent `activity` events whenever the log changes: episodes in all and by state
    (queued, running), steps logged, and this server's queue; the pages update their badges and
    lists from it without a reload."""

    async def stream():
        yield "retry: 2000\n\n"
        last, waited = None, 0.0
        while waited < ACTIVITY_STREAM_S and not await request.is_disconnected():
            queue = _queue(s)
            now = {
                **await asyncio.to_thread(s.store.activity),
                "server_queued": queue["queued"],
                "workers": queue["workers"],
            }
            if now != last:
                last = now
                yield f"event: activity\ndata: {json.dumps(now)}\n\n"
            await asyncio.sleep(ACTIVITY_POLL_S)
            waited += ACTIVITY_POLL_S

    return StreamingResponse(stream(), media_type="text/event-stream", headers={"Cache-Control": "no-cache"})


@router.get("/tasks")
def tasks() -> list[dict]:
    rows = []
    for name in TASK_NAMES:
        task = get_task(name)
        count = task.variation_count()
        rows.append(
            {
                "name": name,
                "variations": count,
                "templates": list(task.templates),
                "instructions": [task.instructions(v)[0] for v in range(min(count, 10))],
            }
        )
    return rows
