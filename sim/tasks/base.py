"""What every task provides, and the waypoint helpers the scripted experts share.

A task builds its scene for a (seed, variation), says when it is solved, and scripts an expert
as a generator of waypoints. Waypoints are computed from the live scene when they are reached
(RLBench's waypoints are relative to the objects), so an expert adapts to where things are.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Iterator

import numpy as np

from sim.actions import Action
from sim.geometry import quat_down, yaw_of
from sim.scene import Scene

# The shared vocabulary of expert sub-steps (stored per step in demos).
PHASES = ("approach", "grasp", "lift", "move", "place", "release", "push", "rotate", "press", "pull", "retreat")


@dataclass(frozen=True)
class Waypoint:
    action: Action
    phase: str

    def __post_init__(self):
        if self.phase not in PHASES:
            raise ValueError(f"unknown phase {self.phase!r}; use one of {PHASES}")


def waypoint(phase: str, position, quaternion, gripper_open: bool, ignore_collisions: bool = False) -> Waypoint:
    return Waypoint(Action.make(position, quaternion, gripper_open, ignore_collisions), phase)


class Task(ABC):
    """One task family. A fresh instance is built for every episode."""

    name: str = ""
    templates: tuple[str, ...] = ()
    # Seconds of physics after the expert's last waypoint before success is read (RLBench steps on too).
    settle_seconds: float = 0.5

    @classmethod
    @abstractmethod
    def variation_count(cls) -> int: ...

    @classmethod
    @abstractmethod
    def variation_words(cls, variation: int) -> tuple:
        """The values that fill the templates' %s / %d for this variation."""

    @classmethod
    def instructions(cls, variation: int) -> list[str]:
        """Every phrasing of the variation; the first is the "single language" one."""
        cls.check_variation(variation)
        words = cls.variation_words(variation)
        phrasings = []
        for template in cls.templates:
            slots = template.count("%")
            values = words if slots == len(words) else words * slots  # "%s ... %s" repeats one word
            phrasings.append(template % tuple(values[:slots]))
        return phrasings

    @classmethod
    def check_variation(cls, variation: int) -> None:
        count = cls.variation_count()
        if not isinstance(variation, (int, np.integer)) or not 0 <= variation < count:
            raise ValueError(f"task {cls.name!r} has variations 0..{count - 1}, got {variation!r}")

    def __init__(self, scene: Scene, variation: int, rng: np.random.Generator):
        self.check_variation(variation)
        self.scene = scene
        self.client = scene.client
        self.variation = int(variation)
        self.rng = rng

    @abstractmethod
    def build(self) -> None:
        """Add this episode's bodies to the (empty) scene, laid out at random from `self.rng`."""

    @abstractmethod
    def success(self) -> bool: ...

    @abstractmethod
    def expert(self) -> Iterator[Waypoint]: ...

    # ------------------------------------------------------------- expert helpers
    def nothing_grasped(self) -> bool:
        return self.scene.grasp is None

    def gripper_yaw(self) -> float:
        return yaw_of(self.scene.robot.tcp_pose()[1])

    @staticmethod
    def pick(position, yaw: float, approach: float = 0.12, lift: float = 0.15) -> Iterator[Waypoint]:
        """Top-down grasp at `position` (the grasp point), then lift straight up."""
        position = np.asarray(position, dtype=float)
        up = np.array([0.0, 0.0, 1.0])
        quat = quat_down(yaw)
        yield waypoint("approach", position + approach * up, quat, True)
        yield waypoint("grasp", position, quat, False, ignore_collisions=True)
        yield waypoint("lift", position + lift * up, quat, False, ignore_collisions=True)

    @staticmethod
    def place(position, yaw: float, approach: float = 0.12, retreat: float = 0.12) -> Iterator[Waypoint]:
        """Carry to above `position`, lower, release, and back off upwards."""
        position = np.asarray(position, dtype=float)
        up = np.array([0.0, 0.0, 1.0])
        quat = quat_down(yaw)
        yield waypoint("move", position + approach * up, quat, False)
        yield waypoint("place", position, quat, False, ignore_collisions=True)
        yield waypoint("release", position, quat, True, ignore_collisions=True)
        yield waypoint("retreat", position + retreat * up, quat, True, ignore_collisions=True)
