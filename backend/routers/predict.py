"""`POST /predict`: one observation and an instruction in, the next keyframe action out."""

from __future__ import annotations

import time

from fastapi import APIRouter, Depends, HTTPException

from backend.codec import CodecError, decode_observation
from backend.resources import Services
from backend.routers.deps import services
from backend.schemas import PredictIn, PredictOut, WhatIfIn
from backend.security import require_token

router = APIRouter(tags=["predict"])


@router.post("/predict", response_model=PredictOut, dependencies=[Depends(require_token)])
def predict(body: PredictIn, s: Services = Depends(services)) -> dict:
    start = time.perf_counter()
    try:
        observation = decode_observation(body.observation.model_dump())
    except CodecError as exc:
        raise HTTPException(status_code=422, detail=str(exc)) from None
    decoded = time.perf_counter()
    with s.predict_lock:  # one agent, one history: each call is an episode of one observation
        s.predictor.reset()
        try:
            action, trace = s.predictor.act(observation, body.instruction, force_code=body.force_code)
        except ValueError as exc:  # the agent's own checks: image size, code range, ...
            raise HTTPException(status_code=422, detail=str(exc)) from None
    acted = time.perf_counter()
    timing = {"decode": (decoded - start) * 1e3, "act": (acted - decoded) * 1e3}
    timing["total"] = (time.perf_counter() - start) * 1e3
    action_dict, trace_dict = action.to_dict(), trace.to_dict()
    prediction_id = s.store.add_prediction(body.instruction, trace.code, action_dict, trace_dict, timing["total"],
                                           run_id=s.run_id)
    return {"id": prediction_id, "action": action_dict, "skill_code": trace.code, "trace": trace_dict,
            "timing_ms": timing}


@router.post("/predict/what-if", dependencies=[Depends(require_token)])
def what_if(body: WhatIfIn, s: Services = Depends(services)) -> dict:
    """The intervention probe: the action under the agent's own code and under every code
    forced in turn, with the distance of each from the agent's own. A probe, not logged."""
    try:
        observation = decode_observation(body.observation.model_dump())
    except CodecError as exc:
        raise HTTPException(status_code=422, detail=str(exc)) from None
    with s.predict_lock:
        s.predictor.reset()
        try:
            return s.predictor.what_if(observation, body.instruction)
        except ValueError as exc:
            raise HTTPException(status_code=422, detail=str(exc)) from None


@router.post("/predict/words", dependencies=[Depends(require_token)])
def word_attribution(body: WhatIfIn, s: Services = Depends(services)) -> dict:
    """Word attribution: each word left out (and each colour, number, position, side or meat
    swapped for another of its kind), with the code and action each variant gets. Not logged."""
    from backend.attribution import attribute

    try:
        observation = decode_observation(body.observation.model_dump())
    except CodecError as exc:
        raise HTTPException(status_code=422, detail=str(exc)) from None
    with s.predict_lock:
        try:
            return attribute(s.predictor, observation, body.instruction)
        except ValueError as exc:
            raise HTTPException(status_code=422, detail=str(exc)) from None
