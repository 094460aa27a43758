"""`POST /predict`: one observation and an instruction in, the next keyframe action out."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TypeVar

from fastapi import APIRouter, Depends, HTTPException

from backend.evaluation.attribution import attribute
from backend.service.codec import CodecError, decode_observation
from backend.service.resources import ServedAgent, Services
from backend.service.routers.deps import served, services
from backend.service.schemas import PredictIn, PredictOut, WhatIfIn
from backend.service.security import require_token
from backend.service.text import text_warnings
from model.agent import Agent
from sim.observation import Observation

router = APIRouter(tags=["predict"])
T = TypeVar("T")


def _observation(body, agent: ServedAgent) -> Observation:
    """The body's observation decoded and checked (sizes from the PNG headers first, then what a
    real camera and gripper can give), before the agent is waited for."""
    size = agent.predictor.config.model.image_size
    try:
        observation = decode_observation(body.observation.model_dump(), size)
        observation.validate(image_size=size)
        return observation
    except CodecError as exc:  # names its field already
        raise HTTPException(status_code=422, detail=str(exc)) from None
    except ValueError as exc:
        raise HTTPException(status_code=422, detail=f"observation: {exc}") from None


def _with_predictor(agent: ServedAgent, call: Callable[[Agent], T]) -> T:
    """One agent, one history, so one call at a time; the agent's own checks (image size, code
    range, ...) become 422s."""
    with agent.predict_lock:
        try:
            return call(agent.predictor)
        except ValueError as exc:
            raise HTTPException(status_code=422, detail=str(exc)) from None


@router.post("/predict", response_model=PredictOut, dependencies=[Depends(require_token)])
def predict(body: PredictIn, s: Services = Depends(services)) -> dict:
    start = time.perf_counter()
    chosen = served(s, body.agent)
    observation = _observation(body, chosen)
    decoded = time.perf_counter()

    def act(agent: Agent):  # each call is an episode of one observation
        agent.reset()
        return agent.act(observation, body.instruction, force_code=body.force_code)

    action, trace = _with_predictor(chosen, act)
    acted = time.perf_counter()
    timing = {"decode": (decoded - start) * 1e3, "act": (acted - decoded) * 1e3}
    timing["total"] = (time.perf_counter() - start) * 1e3
    action_dict, trace_dict = action.to_dict(), trace.to_dict()
    # a forced code is kept as forced and counts for no word (the agent did not choose it)
    prediction_id = s.store.add_prediction(
        body.instruction,
        trace.code,
        action_dict,
        trace_dict,
        timing["total"],
        run_id=chosen.run_id,
        forced=trace.forced,
    )
    return {
        "id": prediction_id,
        "agent": chosen.name,
        "action": action_dict,
        "skill_code": trace.code,
        "trace": trace_dict,
        "timing_ms": timing,
        "warnings": text_warnings(body.instruction),
    }


@router.post("/predict/what-if", dependencies=[Depends(require_token)])
def what_if(body: WhatIfIn, s: Services = Depends(services)) -> dict:
    """The intervention probe: the action under the agent's own code and under every code
    forced in turn, with the distance of each from the agent's own. A probe, not logged."""
    chosen = served(s, body.agent)
    observation = _observation(body, chosen)

    def probe(agent: Agent) -> dict:
        agent.reset()
        return agent.what_if(observation, body.instruction)

    return _with_predictor(chosen, probe)


@router.post("/predict/words", dependencies=[Depends(require_token)])
def word_attribution(body: WhatIfIn, s: Services = Depends(services)) -> dict:
    """Word attribution: each word left out (and each colour, number, position, side or meat
    swapped for another of its kind), with the code and action each variant gets. Not logged."""
    chosen = served(s, body.agent)
    observation = _observation(body, chosen)

    def probe(agent: Agent) -> dict:
        agent.reset()  # each variant is an episode of one observation
        return attribute(agent, observation, body.instruction)

    return _with_predictor(chosen, probe)
