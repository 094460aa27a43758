"""`POST /viewer/show`: put an episode's steps into one view of the 3D viewer (a tab's own)."""

from __future__ import annotations

from fastapi import APIRouter, Depends, HTTPException

from backend.service.resources import Services
from backend.service.routers.deps import services
from backend.service.schemas import ViewerIn
from backend.service.security import require_token
from backend.service.step_scene import StepScene

router = APIRouter(prefix="/viewer", tags=["viewer"])


@router.post("/show", dependencies=[Depends(require_token)])
def show(body: ViewerIn, s: Services = Depends(services)) -> dict:
    if s.viewer is None:
        raise HTTPException(status_code=503, detail="the viewer is off (experact serve --no-viewer)")
    episode = s.store.get_episode(body.episode_id, with_steps=False)
    if episode is None:
        raise HTTPException(status_code=404, detail=f"no episode {body.episode_id}")
    scenes = [blob for _, blob in s.store.get_scenes(body.episode_id)]
    if not scenes or any(blob is None for blob in scenes):
        raise HTTPException(status_code=404, detail=f"episode {body.episode_id} has no 3D scenes to show")
    if body.t >= len(scenes):
        raise HTTPException(
            status_code=422, detail=f"episode {body.episode_id} has steps 0..{len(scenes) - 1}"
        )
    title = f"episode {episode['id']}: {episode['instruction']}"
    s.viewer.show(title, [StepScene.from_bytes(blob) for blob in scenes], body.t, view=body.view)
    return {"viewer_url": s.viewer.url_for(body.view), "view": body.view}
