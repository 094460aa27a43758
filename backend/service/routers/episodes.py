"""Live episodes: submit, list, inspect, frames, and a server-sent-events stream of steps."""

from __future__ import annotations

import asyncio
import json
from typing import Literal

import numpy as np
from fastapi import APIRouter, Depends, HTTPException, Query, Request
from fastapi.responses import FileResponse, JSONResponse, Response, StreamingResponse

from backend.service import export
from backend.service.instructions import SCORE_MEANING, NoMatchingTaskError, match_instruction, unmet_words
from backend.service.resources import Services
from backend.service.routers.deps import AgentQuery, runs, served, services
from backend.service.routers.pages import episodes_page, wants_page
from backend.service.runner import LeaseGoneError, QueueFullError
from backend.service.schemas import MAX_ID, EpisodeId, EpisodeIn, EpisodeQueued, StepIndex
from backend.service.security import require_token
from backend.service.settings import sibling
from backend.service.step_probe import COMPARE_CAMERA, predict_request, probe_step
from backend.service.text import text_warnings
from model.skill import check_codes
from sim import seeds
from sim.cameras import CAMERA_NAMES
from sim.env import default_variation
from sim.tasks import TASK_NAMES, UnknownTaskError, get_task

router = APIRouter(prefix="/episodes", tags=["episodes"])
LIVE_SEED_BASE = seeds.LIVE  # sim/seeds.py: apart from training, selection and report seeds
STREAM_POLL_S = 0.25
PROBE_WAIT_S = 30.0  # a probe request waits this long for a free replay slot, then gets a 503


def _check_code(agent, code: int | None) -> None:
    if code is None:
        return
    try:
        check_codes(code, agent.codebook_size)
    except ValueError as exc:
        raise HTTPException(status_code=422, detail=str(exc)) from None


@router.post("", status_code=202, response_model=EpisodeQueued, dependencies=[Depends(require_token)])
def submit(body: EpisodeIn, s: Services = Depends(services)) -> dict:
    chosen = served(s, body.agent)
    _check_code(chosen.agent, body.force_code)
    variation, match = body.variation, None
    try:
        if body.task == "auto":
            match = match_instruction(body.instruction, encoder=chosen.agent.encoder)
            task = match.task
            variation = match.variation if variation is None else variation
        else:
            task = get_task(body.task).name
    except (
        NoMatchingTaskError
    ) as exc:  # the sentence, and the suggestions as a list the page offers as buttons
        return JSONResponse(
            status_code=422, content={"detail": str(exc), "suggestions": list(exc.suggestions)}
        )
    except UnknownTaskError as exc:
        raise HTTPException(status_code=422, detail=str(exc)) from None
    seed = (
        body.seed
        if body.seed is not None
        else LIVE_SEED_BASE + int(np.random.default_rng().integers(1_000_000))
    )
    if variation is None:
        variation = default_variation(get_task(task), seed)
    try:
        get_task(task).check_variation(variation)
    except ValueError as exc:
        raise HTTPException(status_code=422, detail=str(exc)) from None
    warnings = [*text_warnings(body.instruction), *unmet_words(body.instruction, task, variation)]
    matched = {**match.to_dict(), "score_meaning": SCORE_MEANING[match.method]} if match is not None else None
    try:  # the match and the warnings are kept with the episode: reopened, it says what was asked
        episode_id = chosen.runner.submit(
            task,
            variation,
            seed,
            body.instruction,
            body.max_steps,
            body.force_code,
            run_id=chosen.run_id,
            notes={"match": matched, "warnings": warnings},
        )
    except (QueueFullError, LeaseGoneError) as exc:
        raise HTTPException(status_code=503, detail=str(exc)) from None
    return {
        "id": episode_id,
        "status": "queued",
        "task": task,
        "variation": variation,
        "seed": seed,
        "instruction": body.instruction,
        "variation_instruction": variation_instruction(task, variation),
        "agent": chosen.name,
        "match": matched,
        "warnings": warnings,
    }


def variation_instruction(task: str, variation: int | None) -> str | None:
    """The words of the variation itself (its first template): what the episode is scored on."""
    if task not in TASK_NAMES or variation is None:
        return None
    try:
        return get_task(task).instructions(variation)[0]
    except ValueError:
        return None


def _frame_urls(episode_id: int, t: int) -> dict[str, str]:
    """The observation before step t (t = the step count: after the last), one PNG per camera."""
    return {camera: f"/episodes/{episode_id}/frames/{t}/{camera}.png" for camera in CAMERA_NAMES}


def _step_view(episode_id: int, step: dict) -> dict:
    return {
        "t": step["t"],
        "skill_code": step["skill_code"],
        "forced": step["forced"],
        "action": step["action"],
        "confidences": step["confidences"],
        "phase": step["phase"],
        "nearest": step.get("nearest"),
        "frame_url": f"/episodes/{episode_id}/frames/{step['t']}/front.png",
        "frame_urls": _frame_urls(episode_id, step["t"]),
    }


def _agent_name(s: Services, episode: dict) -> str | None:
    """The name of the served agent whose run logged the episode; None for another model's."""
    owner = s.agent_of_run(episode.get("run_id"))
    return owner.name if owner is not None else None


def _episode_view(s: Services, episode: dict) -> dict:
    """The summary with `steps` (a count there) replaced by the steps themselves."""
    view = dict(episode)
    view["agent"] = _agent_name(s, episode)
    steps, frame_ts = view.pop("steps_detail", []), view.pop("frame_ts", [])
    view["steps"] = [_step_view(episode["id"], step) for step in steps]
    view["variation_instruction"] = variation_instruction(episode["task"], episode.get("variation"))
    done = episode["status"] in ("finished", "failed") and len(steps) in frame_ts
    view["final_frame_url"] = f"/episodes/{episode['id']}/frames/{len(steps)}/front.png" if done else None
    view["final_frame_urls"] = _frame_urls(episode["id"], len(steps)) if done else None
    return view


def _get(s: Services, episode_id: int) -> dict:
    episode = s.store.get_episode(episode_id)
    if episode is None:
        raise HTTPException(status_code=404, detail=f"no episode {episode_id}")
    return episode


@router.get("", response_model=None)
def list_episodes(
    request: Request,
    s: Services = Depends(services),
    task: str | None = None,
    source: str | None = Query(None, pattern="^(live|eval|predict)$"),
    status: str | None = Query(None, pattern="^(queued|running|finished|failed)$"),
    success: bool | None = None,
    limit: int = Query(50, ge=1, le=500),
    offset: int = Query(0, ge=0, le=MAX_ID),
    agent: AgentQuery = None,
) -> dict | FileResponse:
    """The episode log, newest first, filtered and paged (JSON); a browser's visit gets the Episodes
    page, which reads this list."""
    if wants_page(request):
        return episodes_page()
    if task is not None and task not in TASK_NAMES:
        raise HTTPException(
            status_code=422, detail=f"unknown task {task!r}; known tasks: {', '.join(TASK_NAMES)}"
        )
    total, items = s.store.list_episodes(
        task=task,
        source=source,
        status=status,
        success=success,
        limit=limit,
        offset=offset,
        runs=runs(s, agent),
    )
    return {"total": total, "items": [{**item, "agent": _agent_name(s, item)} for item in items]}


@router.get("/{episode_id}")
def get_episode(episode_id: EpisodeId, s: Services = Depends(services)) -> dict:
    return _episode_view(s, _get(s, episode_id))


@router.get("/{episode_id}/frames/{t}/{camera}.png", response_class=Response)
def frame(episode_id: EpisodeId, t: StepIndex, camera: str, s: Services = Depends(services)) -> Response:
    if camera not in CAMERA_NAMES:  # a name from a fixed list, never a path
        raise HTTPException(
            status_code=404, detail=f"unknown camera {camera!r}; cameras: {', '.join(CAMERA_NAMES)}"
        )
    _get(s, episode_id)
    png = s.store.get_frame(episode_id, t, camera)
    if png is None:
        raise HTTPException(status_code=404, detail=f"episode {episode_id} has no frame {t} for {camera}")
    return Response(png, media_type="image/png", headers={"Cache-Control": "max-age=86400, immutable"})


def _export_parts(s: Services, episode_id: int) -> tuple[dict, list[dict], dict]:
    episode = _get(s, episode_id)
    steps = episode.pop("steps_detail", [])
    episode.pop("frame_ts", None)
    meta = {
        **episode,
        "agent": _agent_name(s, episode),
        "variation_instruction": variation_instruction(episode["task"], episode.get("variation")),
    }
    return meta, steps, export.episode_frames(s.store, episode_id, len(steps))


def _attachment(name: str) -> dict:
    return {"Content-Disposition": f'attachment; filename="{name}"'}


@router.get("/{episode_id}/export", response_class=Response)
def export_episode(
    episode_id: EpisodeId,
    format: Literal["json", "hdf5"] = Query(
        "json",
        description="json: the record, every step (code, action, trace, phase) and every frame (base64 PNG); "
        "hdf5: images per camera, actions, codes and traces as arrays",
    ),
    s: Services = Depends(services),
) -> Response:
    """The whole episode as one file a researcher takes away (backend/service/export.py)."""
    parts = _export_parts(s, episode_id)
    if format == "hdf5":
        return Response(
            export.to_hdf5(*parts),
            media_type="application/x-hdf5",
            headers=_attachment(f"episode-{episode_id}.h5"),
        )
    return JSONResponse(export.to_json(*parts), headers=_attachment(f"episode-{episode_id}.json"))


def _replayed(s: Services, episode_id: int, t: int, build):
    """`build(agent, episode, t, logged_png, image_size)` over a replay of the episode to step t, in
    one of the probe slots; a failed replay or the agent's own checks become 422s."""
    episode = _get(s, episode_id)
    if episode["task"] not in TASK_NAMES:
        raise HTTPException(
            status_code=422, detail=f"episode {episode_id} is of unknown task {episode['task']!r}"
        )
    owner = (
        s.agent_of_run(episode.get("run_id")) or s.default
    )  # another model's episode: the default replays it
    if not s.probe_slots.acquire(timeout=PROBE_WAIT_S):
        raise HTTPException(status_code=503, detail="other probes are replaying episodes; try again shortly")
    try:
        return build(
            sibling(owner.agent),
            episode,
            t,
            s.store.get_frame(episode_id, t, COMPARE_CAMERA),
            owner.agent.config.model.image_size,
        )
    except ValueError as exc:  # ReplayError, or the agent's own checks
        raise HTTPException(status_code=422, detail=str(exc)) from None
    finally:
        s.probe_slots.release()


@router.post("/{episode_id}/steps/{t}/probe", dependencies=[Depends(require_token)])
def probe(episode_id: EpisodeId, t: StepIndex, s: Services = Depends(services)) -> dict:
    """At step t of a logged episode: the action under every skill code forced in turn, and
    each word left out or swapped. The step is rebuilt by replaying the episode in a fresh
    simulator (seconds); the answer says whether the replay matched the logged camera image.
    A probe, not logged."""
    return _replayed(s, episode_id, t, probe_step)


@router.get("/{episode_id}/steps/{t}/request")
def step_request(episode_id: EpisodeId, t: StepIndex, s: Services = Depends(services)) -> JSONResponse:
    """Step t of a logged episode as a ready POST /predict body (its instruction and the observation
    rebuilt by replaying the episode, as the step probe does). /predict acts with no history, as at
    an episode's first step, so past step 0 its answer may differ from the logged action. Headers
    say whether the replay matched the logged camera image."""
    body, check = _replayed(s, episode_id, t, predict_request)
    matches = check["matches_log"]
    return JSONResponse(
        body,
        headers={
            "X-Replay-Matches-Log": "unknown" if matches is None else str(matches).lower(),
            "Content-Disposition": f'attachment; filename="episode-{episode_id}-step-{t}.json"',
        },
    )


def _sse(event: str, data) -> str:
    return f"event: {event}\ndata: {json.dumps(data)}\n\n"


@router.get("/{episode_id}/events")
async def events(episode_id: EpisodeId, s: Services = Depends(services)) -> StreamingResponse:
    """Steps as they happen (the ones already taken first), then the finished episode."""
    episode = await asyncio.to_thread(s.store.get_episode, episode_id, False)
    if episode is None:
        raise HTTPException(status_code=404, detail=f"no episode {episode_id}")

    async def stream():
        last_t, last_status = -1, None
        while True:
            episode = await asyncio.to_thread(s.store.get_episode, episode_id, False)
            if episode["status"] != last_status:
                last_status = episode["status"]
                yield _sse("status", {"status": last_status})
            for step in await asyncio.to_thread(s.store.get_steps_after, episode_id, last_t):
                last_t = step["t"]
                yield _sse("step", _step_view(episode_id, step))
            if episode["status"] in ("finished", "failed"):
                full = await asyncio.to_thread(s.store.get_episode, episode_id)
                yield _sse("done", _episode_view(s, full))
                return
            await asyncio.sleep(STREAM_POLL_S)

    return StreamingResponse(stream(), media_type="text/event-stream", headers={"Cache-Control": "no-cache"})
