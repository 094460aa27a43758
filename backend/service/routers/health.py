"""Model identity, service state, and the task list."""

from __future__ import annotations

from fastapi import APIRouter, Depends

from backend.service.resources import Services
from backend.service.routers.deps import services
from backend.service.settings import model_info
from db import url_kind
from sim.tasks import TASK_NAMES, get_task

router = APIRouter(tags=["model"])


@router.get("/health")
def health(s: Services = Depends(services)) -> dict:
    return {
        "status": "ok", "model": model_info(s.agent), "database": {"kind": url_kind(s.settings.db_url)},
        "viewer_url": s.viewer_url, "auth_required": bool(s.settings.api_token),
        "workers": s.runner.workers, "queued": s.runner.queued,
    }


@router.get("/tasks")
def tasks() -> list[dict]:
    rows = []
    for name in TASK_NAMES:
        task = get_task(name)
        count = task.variation_count()
        rows.append({"name": name, "variations": count, "templates": list(task.templates),
                     "instructions": [task.instructions(v)[0] for v in range(min(count, 10))]})
    return rows
