"""The keyframe action (the agent's output contract, docs/architecture.md) and the ways executing one can fail."""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import numpy as np


class InvalidActionError(ValueError):
    """The action itself is malformed (NaN, wrong shape, zero quaternion): a caller's bug."""


class Failure(str, Enum):  # noqa: UP042 (a StrEnum's str() and format() differ from this one's)
    """Why executing an action ended the episode (the paper's failure classes)."""

    # No path reaches the pose: out of the arm's reach, reached only in collision, or no
    # collision-free path found within the planner's budget (RLBench's "invalid path").
    INVALID_PATH = "invalid_path"
    OUT_OF_WORKSPACE = "out_of_workspace"  # the target lies outside the scene bounds
    # Reasons of episodes under the "straight" motion rules (sim/scene.py), kept so older logs read:
    IK_FAILED = "ik_failed"  # the straight path had no IK solution
    COLLISION = "collision"  # the straight path hit the scene and collisions were not ignored
    MAX_STEPS = "max_steps"  # the episode ran out of keyframe steps (set by the runner)


@dataclass(frozen=True)
class Action:
    """A keyframe target for the gripper, as in PerAct."""

    position: tuple[float, float, float]
    quaternion: tuple[float, float, float, float]  # x, y, z, w
    gripper_open: bool
    ignore_collisions: bool = False

    @classmethod
    def make(cls, position, quaternion, gripper_open, ignore_collisions=False) -> Action:
        """Validate and normalise: floats, a unit quaternion, finite values."""
        pos = np.asarray(position, dtype=float).reshape(-1)
        quat = np.asarray(quaternion, dtype=float).reshape(-1)
        if pos.shape != (3,):
            raise InvalidActionError(f"position must have 3 values, got {pos.shape[0]}")
        if quat.shape != (4,):
            raise InvalidActionError(f"quaternion must have 4 values (x, y, z, w), got {quat.shape[0]}")
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(quat))):
            raise InvalidActionError(f"action has non-finite values: position={pos}, quaternion={quat}")
        norm = float(np.linalg.norm(quat))
        if norm < 1e-6:
            raise InvalidActionError("quaternion has zero length")
        quat = quat / norm
        return cls(
            position=tuple(float(v) for v in pos),
            quaternion=tuple(float(v) for v in quat),
            gripper_open=bool(gripper_open),
            ignore_collisions=bool(ignore_collisions),
        )

    def to_dict(self) -> dict:
        return {
            "position": list(self.position),
            "quaternion": list(self.quaternion),
            "gripper_open": self.gripper_open,
            "ignore_collisions": self.ignore_collisions,
        }

    @classmethod
    def from_dict(cls, data: dict) -> Action:
        return cls.make(
            data["position"], data["quaternion"], data["gripper_open"], data.get("ignore_collisions", False)
        )
