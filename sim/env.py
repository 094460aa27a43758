"""The environment an agent (or the expert) acts in: reset a task, step keyframe actions."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from itertools import islice

import numpy as np
import pybullet as p

from sim.actions import Action, Failure
from sim.cameras import CAMERA_NAMES
from sim.objects import link_name
from sim.observation import Observation
from sim.scene import Scene
from sim.tasks import get_task
from sim.tasks.base import NotInLayoutError, Task, Waypoint


@dataclass
class StepResult:
    observation: Observation | None
    success: bool
    failure: Failure | None  # set when the action could not be executed; the episode is over

    @property
    def done(self) -> bool:
        return self.success or self.failure is not None


def default_variation(task_cls: type[Task], seed: int) -> int:
    """The variation a seed gets when none is asked for: uniform, fixed by the seed."""
    return int(np.random.default_rng([seed, 1]).integers(task_cls.variation_count()))


class TaskEnv:
    def __init__(self, task: str, image_size: int = 128, cameras: tuple[str, ...] = CAMERA_NAMES):
        self.task_cls = get_task(task)
        unknown = set(cameras) - set(CAMERA_NAMES)
        if unknown:
            raise ValueError(f"unknown cameras {sorted(unknown)}; choose from {CAMERA_NAMES}")
        self.cameras = tuple(cameras)
        self.scene = Scene(image_size=image_size)
        self.task: Task | None = None
        self.seed: int | None = None
        self.timestep = 0

    @property
    def name(self) -> str:
        return self.task_cls.name

    @property
    def variation(self) -> int:
        return self.task.variation

    @property
    def instructions(self) -> list[str]:
        return self.task_cls.instructions(self.task.variation)

    @property
    def layout_variation(self) -> int:
        """The variation whose scene this is (the variation itself unless reset as a layout partner)."""
        return self.task.layout_variation

    def reset(
        self,
        seed: int,
        variation: int | None = None,
        render: bool = True,
        layout_variation: int | None = None,
    ) -> Observation | None:
        """`layout_variation`: the scene `layout_variation` gets on this seed, with `variation`'s
        instruction and target in it (a layout partner); `NotInLayoutError` where that scene has
        nothing the variation names."""
        if variation is None:
            variation = default_variation(self.task_cls, seed)
        self.task_cls.check_variation(variation)
        self.scene.reset(seed)
        self.task = self.task_cls(self.scene, variation, np.random.default_rng(seed), layout_variation)
        self.task.build()
        self.scene.settle(0.3)
        self.seed = int(seed)
        self.timestep = 0
        return self.observe() if render else None

    def _require_reset(self) -> None:
        if self.task is None:
            raise RuntimeError("call reset() before stepping the environment")

    def observe(self) -> Observation:
        self._require_reset()
        scene = self.scene
        pos, quat = scene.robot.tcp_pose()
        return Observation(
            cameras=scene.render(self.cameras),
            gripper_pose=np.concatenate([pos, quat]),
            gripper_open=float(scene.gripper_open),
            finger_positions=scene.finger_positions(),
            timestep=self.timestep,
        )

    def step(self, action: Action, render: bool = True) -> StepResult:
        """Execute one keyframe action; a failure to execute it ends the episode."""
        self._require_reset()
        if not isinstance(action, Action):
            raise TypeError(f"expected an Action, got {type(action).__name__}")
        failure = self.scene.execute(action)
        self.timestep += 1
        if failure is not None:
            return StepResult(None, False, failure)
        return StepResult(self.observe() if render else None, self.success(), None)

    def success(self) -> bool:
        self._require_reset()
        return bool(self.task.success())  # tasks often compute it with numpy

    def expert(self) -> Iterator[Waypoint]:
        self._require_reset()
        return self.task.expert()

    def layout(self) -> dict:
        """Where every task body is and what colour it has, now: two resets with the same layout
        show the agent the same scene (see `same_layout`)."""
        self._require_reset()
        return {"bodies": self.scene.low_dim_state()["bodies"], "colors": self.scene.visual_colors()}

    def same_layout_variations(self, seed: int, limit: int | None = None) -> list[int]:
        """The other variations that name something in the current scene on this seed, nearest
        first: reset with `layout_variation` set to the current one, each shows this scene (the
        three drawers of one cabinet; the other of the two jars). The env is back at its own
        variation afterwards."""
        own, layout = self.variation, self.layout_variation
        try:
            return list(islice(self.iter_same_layout_variations(seed), limit))
        finally:
            self.reset(seed, own, render=False, layout_variation=layout)

    def iter_same_layout_variations(self, seed: int) -> Iterator[int]:
        """The same, lazily, for a caller that stops when it has enough (stack_blocks has 60
        variations to try). Each candidate is tried by resetting this env to it, so between
        yields the env is wherever the caller left it."""
        self._require_reset()
        own, layout, count = self.variation, self.layout_variation, self.task_cls.variation_count()
        reference = self.layout()
        candidates = self.task.partner_candidates()  # each try is a reset: skip those that cannot pass
        for offset in range(1, count):
            other = (own + offset) % count
            if candidates is not None and other not in candidates:
                continue
            if self.reset_in_layout(seed, other, layout, reference):
                yield other

    def reset_in_layout(self, seed: int, variation: int, layout_variation: int, reference: dict) -> bool:
        """Reset to `variation` in the scene `layout_variation` has on this seed (a task that builds
        each variation's own scene: in its own); whether that is the scene `reference` (a
        `layout()`) records. False, too, where the scene has nothing the variation names."""
        try:
            self.reset(
                seed,
                variation,
                render=False,
                layout_variation=layout_variation if self.task_cls.partners_by_name else None,
            )
        except NotInLayoutError:
            return False
        return same_layout(reference, self.layout())

    def part_name(self, body: int, link: int = -1) -> str:
        """A part as a person names it: the link's name where the task gave one (the "top handle",
        the "left tap"), else its body's ("faucet", "red jar"), underscores as spaces."""
        name = link_name(self.scene.client, body, link) if link >= 0 else ""
        return (name or self.scene.body_name(body) or f"body {body}").replace("_", " ")

    def nearest_part(self, point) -> tuple[str, float]:
        """The task's body (or link) whose bounding box lies nearest `point` (3,), and how far (m; 0 inside)."""
        self._require_reset()
        point, client, best = np.asarray(point, dtype=float), self.scene.client, (float("inf"), -1, -1)
        for body in self.scene.bodies.values():
            for link in range(-1, p.getNumJoints(body, physicsClientId=client)):
                low, high = (np.asarray(corner) for corner in p.getAABB(body, link, physicsClientId=client))
                distance = float(np.linalg.norm(np.maximum(0.0, np.maximum(low - point, point - high))))
                if distance < best[0]:
                    best = (distance, body, link)
        distance, body, link = best
        return self.part_name(body, link), distance

    def close(self) -> None:
        self.scene.close()

    def __enter__(self) -> TaskEnv:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def same_layout(a: dict, b: dict, atol: float = 1e-6) -> bool:
    """Two `TaskEnv.layout()`s show the same scene: the same bodies, poses, joints and colours."""
    if a["bodies"].keys() != b["bodies"].keys() or a["colors"].keys() != b["colors"].keys():
        return False
    if any(len(a["colors"][name]) != len(b["colors"][name]) for name in a["colors"]):
        return False
    for name, body in a["bodies"].items():
        other = b["bodies"][name]
        if (
            len(body["joints"]) != len(other["joints"])
            or not np.allclose(body["pose"], other["pose"], atol=atol)
            or not np.allclose(body["joints"], other["joints"], atol=atol)
        ):
            return False
    return all(np.allclose(a["colors"][key], b["colors"][key]) for key in a["colors"])
