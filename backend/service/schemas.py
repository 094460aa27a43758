"""Request and response bodies of the HTTP API (pydantic v2); docs/api.md is the prose."""

from __future__ import annotations

from typing import Annotated, Literal

import numpy as np
from fastapi import Path
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, StrictInt, field_validator

from model.agent import clean_instruction
from model.inputs import FINGER_OPEN_M
from sim.cameras import CAMERA_NAMES
from sim.geometry import SCENE_BOUNDS

POSE_MARGIN_M = 0.5  # a gripper pose this far outside the scene bounds is no observation of this robot
FINGER_MARGIN_M = 0.005

# Every integer the API takes fits the database's 64-bit columns, so none reaches SQLite as an
# OverflowError: ids and offsets up to this, steps and codes far below.
MAX_ID = 2**63 - 1
MAX_STEP = 10_000
MAX_CODE = 4096

EpisodeId = Annotated[int, Path(ge=1, le=MAX_ID, description="an episode's id")]
StepIndex = Annotated[int, Path(ge=0, le=MAX_STEP, description="a step of the episode, from 0")]
SkillCode = Annotated[int, Path(ge=0, le=MAX_CODE, description="a skill code")]


class Strict(BaseModel):
    # strict: `true` is not the integer 1 nor "3" the integer 3; no NaN or infinity anywhere
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)


def _square(n: int):
    def check(rows: list[list[float]]) -> list[list[float]]:
        if len(rows) != n or any(len(row) != n for row in rows):
            raise ValueError(f"must be {n} x {n}")
        return rows

    return AfterValidator(check)


# The hard cap is far above the agent's limit so that a long instruction gets the agent's sentence.
Instruction = Annotated[str, Field(max_length=100_000), AfterValidator(clean_instruction)]


class DepthIn(Strict):
    encoding: Literal["float32", "png16_mm"] = Field(
        description="float32: raw little-endian float32 metres; png16_mm: 16-bit grayscale PNG in millimetres"
    )
    data: str = Field(description="base64")


class CameraIn(Strict):
    rgb_png: str = Field(description="base64 PNG, H x W x 3 (the model's image_size square)")
    depth: DepthIn
    intrinsics: Annotated[list[list[float]], _square(3)]
    extrinsics: Annotated[list[list[float]], _square(4), Field(description="camera-to-world, OpenCV axes")]


class ObservationIn(Strict):
    cameras: dict[str, CameraIn]
    gripper_pose: list[float] = Field(min_length=7, max_length=7, description="x, y, z, qx, qy, qz, qw")
    gripper_open: float = Field(ge=0.0, le=1.0)
    finger_positions: list[float] = Field(min_length=2, max_length=2)
    timestep: int = Field(ge=0, le=10_000)

    @field_validator("cameras")
    @classmethod
    def _cameras(cls, value):
        if set(value) != set(CAMERA_NAMES):
            raise ValueError(f"cameras must be exactly {list(CAMERA_NAMES)}, got {sorted(value)}")
        return value

    @field_validator("gripper_pose")
    @classmethod
    def _pose(cls, value):
        low, high = np.asarray(SCENE_BOUNDS[:3]) - POSE_MARGIN_M, np.asarray(SCENE_BOUNDS[3:]) + POSE_MARGIN_M
        if not np.all((low <= value[:3]) & (value[:3] <= high)):
            raise ValueError(
                f"gripper_pose's position must lie within the scene bounds plus {POSE_MARGIN_M} m: "
                f"x {low[0]:g}..{high[0]:g}, y {low[1]:g}..{high[1]:g}, z {low[2]:g}..{high[2]:g} metres"
            )
        if not abs(float(np.linalg.norm(value[3:])) - 1.0) <= 0.01:
            raise ValueError("gripper_pose's quaternion (qx, qy, qz, qw) must have unit length (within 0.01)")
        return value

    @field_validator("finger_positions")
    @classmethod
    def _fingers(cls, value):
        if not all(-FINGER_MARGIN_M <= v <= FINGER_OPEN_M + FINGER_MARGIN_M for v in value):
            raise ValueError(
                f"finger_positions are each finger's joint in metres: 0 (closed) to {FINGER_OPEN_M} "
                f"(open), within {FINGER_MARGIN_M} m"
            )
        return value


AGENT_NAME = r"^[A-Za-z0-9._-]{1,64}$"
AgentField = Field(
    default=None,
    pattern=AGENT_NAME,
    description="which of the server's agents (GET /agents) acts; left out, the default one",
)


class PredictIn(Strict):
    instruction: Instruction
    observation: ObservationIn
    agent: str | None = AgentField
    force_code: StrictInt | None = Field(
        default=None, ge=0, le=MAX_CODE, description="force this skill code into the bottom level"
    )


class WhatIfIn(Strict):
    instruction: Instruction
    observation: ObservationIn
    agent: str | None = AgentField


class ActionOut(BaseModel):
    position: list[float]
    quaternion: list[float]
    gripper_open: bool
    ignore_collisions: bool


class PredictOut(BaseModel):
    id: int
    agent: str
    action: ActionOut
    skill_code: int | None
    trace: dict
    timing_ms: dict[str, float]
    warnings: list[str] = Field(
        default=[],
        description="what the agent may have misread or cannot do: a word "
        "that mixes letters of two scripts, a colour or count "
        "the variation run does not have",
    )


class EpisodeIn(Strict):
    instruction: Instruction
    task: str = Field(default="auto", description="a task name, or auto: the task whose phrasings match best")
    variation: int | None = Field(default=None, ge=0, le=MAX_STEP)
    seed: int | None = Field(default=None, ge=0, le=2**31 - 1)
    force_code: int | None = Field(default=None, ge=0, le=MAX_CODE)
    max_steps: int = Field(default=25, ge=1, le=50)
    agent: str | None = AgentField


class MatchCandidate(BaseModel):
    task: str
    variation: int
    instruction: str
    score: float


class MatchOut(MatchCandidate):
    runner_up: MatchCandidate | None
    method: str = Field(description="words, or words+encoder where the agent reads a pretrained text encoder")
    score_meaning: str = Field(description="what the score measures, in one sentence (0 to 1)")
    shared_words: list[str] = Field(
        description="the instruction's words that name this task (drawer, jar, button, ...)"
    )


class EpisodeQueued(BaseModel):
    id: int
    status: str
    task: str
    variation: int
    seed: int
    instruction: str
    variation_instruction: str | None = Field(
        description="the variation's own words, which the episode is scored on"
    )
    agent: str = Field(description="the agent that runs it")
    match: MatchOut | None = Field(description="how task=auto chose the task and variation; null when named")
    warnings: list[str] = Field(
        default=[],
        description="what the agent may have misread or cannot do: a word "
        "that mixes letters of two scripts, a colour or count "
        "the variation run does not have",
    )


class ViewerIn(Strict):
    episode_id: int = Field(ge=1, le=MAX_ID)
    t: int = Field(default=0, ge=0, le=MAX_STEP)
    # Each dashboard tab names its own view, so one tab's "open in 3D" never changes another's.
    view: str = Field(default="default", pattern=r"^[A-Za-z0-9_-]{1,64}$")
