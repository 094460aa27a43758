"""What every task provides, and the waypoint helpers the scripted experts share.

A task builds its scene for a (seed, variation), says when it is solved, and scripts an expert
as a generator of waypoints. Waypoints are computed from the live scene when they are reached
(RLBench's waypoints are relative to the objects), so an expert adapts to where things are.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from sim.actions import Action
from sim.geometry import quat_down, rotate_z, yaw_of
from sim.objects import Placement, base_pose
from sim.scene import ROBOT_BASE, Scene

# The shared vocabulary of expert sub-steps (stored per step in demos).
PHASES = (
    "approach",
    "grasp",
    "lift",
    "move",
    "place",
    "release",
    "push",
    "rotate",
    "press",
    "pull",
    "retreat",
)


@dataclass(frozen=True)
class Waypoint:
    action: Action
    phase: str

    def __post_init__(self):
        if self.phase not in PHASES:
            raise ValueError(f"unknown phase {self.phase!r}; use one of {PHASES}")


# Low top-down grasps are solved accurately only at a comfortable distance from the robot's
# base: too close the elbow folds up, too far the arm stretches.
COMFORTABLE_REACH = (0.42, 0.68)  # metres from the base, horizontally
MAX_ABS_Y = 0.25


def sample_layout(rng: np.random.Generator, radii, area, yaw_range: float):
    """One spot per radius in `area` (layout frame), the layout turned by a random yaw about a random centre.

    Resampled until every spot is within comfortable reach, so each seed still gives one layout.
    """
    for _ in range(200):
        yaw = float(rng.uniform(-yaw_range, yaw_range))
        center = np.array([rng.uniform(0.12, 0.24), rng.uniform(-0.08, 0.08)])
        try:
            spots = [
                center + rotate_z((*xy, 0.0), yaw)[:2] for xy in Placement(*area).sample_many(rng, radii)
            ]
        except RuntimeError:  # no room for them all: another centre and yaw
            continue
        reach = [np.linalg.norm(xy - np.asarray(ROBOT_BASE[:2])) for xy in spots]
        if all(COMFORTABLE_REACH[0] <= r <= COMFORTABLE_REACH[1] for r in reach) and all(
            abs(xy[1]) <= MAX_ABS_Y for xy in spots
        ):
            return yaw, spots
    raise RuntimeError("no reachable layout found")


def waypoint(
    phase: str, position, quaternion, gripper_open: bool, ignore_collisions: bool = False
) -> Waypoint:
    return Waypoint(Action.make(position, quaternion, gripper_open, ignore_collisions), phase)


class NotInLayoutError(ValueError):
    """The variation names a body the layout's scene does not have (a jar colour not on the table)."""


def two_colors(task: Task) -> tuple[tuple[str, str], str]:
    """The two jars' (holders') paints, in placement order, and the one the variation names: the
    layout's variation paints the first, the seed draws the second, and a layout partner names
    the second (`NotInLayoutError` for a colour that is neither)."""
    first = task.variation_names[task.layout_variation]
    others = [name for name in task.variation_names if name != first]
    pair = (first, others[int(task.rng.integers(len(others)))])
    named = task.variation_names[task.variation]
    task.painted = pair  # for `partner_candidates`
    if named not in pair:
        raise NotInLayoutError(
            f"{task.name} variation {task.variation} names {named}, but the layout of "
            f"variation {task.layout_variation} has only {', '.join(pair)}"
        )
    return pair, named


class Task(ABC):
    """One task family. A fresh instance is built for every episode."""

    name: str = ""
    templates: tuple[str, ...] = ()
    # Phrasings that are not among the templates (plain requests, synonyms, reordered clauses),
    # with the templates' slots: whether an agent reads language it was not trained on
    # (`experact eval --phrasings paraphrases`). Never used in training.
    paraphrases: tuple[str, ...] = ()
    # Seconds of physics after the expert's last waypoint before success is read (RLBench steps on too).
    settle_seconds: float = 0.5

    # The word that names each variation, for tasks a plain list describes (the others override
    # `variation_count` and `variation_words`).
    variation_names: tuple[str, ...] = ()
    # True where the variation draws the scene (its colour paints the first jar) and a layout partner
    # is that scene with another of its bodies named (`layout_variation`, `two_colors`).
    partners_by_name: bool = False
    # The colours the instructions can name (name -> rgb, as painted on the bodies they name): a demo
    # records where each is seen, so training may swap them, words and pixels alike.
    colors: dict[str, tuple[float, float, float]] = {}

    @classmethod
    def variation_count(cls) -> int:
        return len(cls.variation_names)

    @classmethod
    def variation_words(cls, variation: int) -> tuple:
        """The values that fill the templates' %s / %d for this variation."""
        return (cls.variation_names[variation],)

    @classmethod
    def instructions(cls, variation: int) -> list[str]:
        """Every phrasing of the variation; the first is the "single language" one."""
        return cls._fill(cls.templates, variation)

    @classmethod
    def paraphrased(cls, variation: int) -> list[str]:
        """The variation in the paraphrases' words (none of them a template's)."""
        return cls._fill(cls.paraphrases, variation)

    @classmethod
    def _fill(cls, templates: tuple[str, ...], variation: int) -> list[str]:
        cls.check_variation(variation)
        words = cls.variation_words(variation)
        phrasings = []
        for template in templates:
            slots = template.count("%")
            values = words if slots == len(words) else words * slots  # "%s ... %s" repeats one word
            phrasings.append(template % tuple(values[:slots]))
        return phrasings

    @classmethod
    def check_variation(cls, variation: int) -> None:
        count = cls.variation_count()
        if not isinstance(variation, (int, np.integer)) or not 0 <= variation < count:
            raise ValueError(f"task {cls.name!r} has variations 0..{count - 1}, got {variation!r}")

    def __init__(
        self, scene: Scene, variation: int, rng: np.random.Generator, layout_variation: int | None = None
    ):
        """`layout_variation`: build the scene that variation gets on this seed, and name in it the
        body `variation` names (a layout partner; see `NotInLayoutError`); only for tasks whose
        scene depends on the variation (`partners_by_name`)."""
        self.check_variation(variation)
        if layout_variation is not None:
            self.check_variation(layout_variation)
            if layout_variation != variation and not self.partners_by_name:
                raise ValueError(
                    f"task {self.name!r} builds each variation's own scene: layout_variation "
                    f"{layout_variation} for variation {variation} would name nothing"
                )
        self.scene = scene
        self.client = scene.client
        self.variation = int(variation)
        self.layout_variation = self.variation if layout_variation is None else int(layout_variation)
        self.rng = rng

    def partner_candidates(self) -> list[int] | None:
        """After `build`: the variations that can name something in this scene, where the task
        knows them (the two jars' colours: one reset to try instead of all 19); None where any may."""
        if not self.partners_by_name:
            return None
        return [self.variation_names.index(name) for name in self.painted]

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

    def tcp_for_held(self, body: int, object_position, yaw: float) -> np.ndarray:
        """The TCP position that puts the held `body`'s frame at `object_position`, gripper at `yaw` (down).

        Reads the object's offset in the gripper frame live, so grasp offsets do not become
        placement errors.
        """
        tcp_pos, tcp_quat = self.scene.robot.tcp_pose()
        object_pos, _ = base_pose(self.client, body)
        local = Rotation.from_quat(tcp_quat).inv().apply(object_pos - tcp_pos)
        return np.asarray(object_position) - Rotation.from_quat(quat_down(yaw)).apply(local)

    def place_and_twist(
        self, body: int, seat, yaw: float, twist: float, release_apart: bool = False
    ) -> Iterator[Waypoint]:
        """Carry the held `body` above `seat`, lower it there, turn it by `twist` about the
        vertical while holding it (screwing) and let go there: at the end of the turn (close_jar's
        last RLBench waypoint), or with `release_apart` as a waypoint of its own (light_bulb_in's).
        No retreat: the episode ends on success."""
        seat = np.asarray(seat, dtype=float)
        above = seat + np.array([0.0, 0.0, 0.1])
        yield waypoint("move", self.tcp_for_held(body, above, yaw), quat_down(yaw), False)
        yield waypoint(
            "place", self.tcp_for_held(body, seat, yaw), quat_down(yaw), False, ignore_collisions=True
        )
        turned = yaw + twist
        tcp = self.tcp_for_held(body, seat, turned)  # same spot, the object turned about its own axis
        yield waypoint("rotate", tcp, quat_down(turned), not release_apart, ignore_collisions=True)
        if release_apart:
            yield waypoint("release", tcp, quat_down(turned), True, ignore_collisions=True)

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
    def place(position, yaw: float, approach: float = 0.12) -> Iterator[Waypoint]:
        """Carry to above `position`, lower and let go there (the gripper opens at the end of the
        lowering, as RLBench's place waypoint does; no retreat)."""
        position = np.asarray(position, dtype=float)
        up = np.array([0.0, 0.0, 1.0])
        quat = quat_down(yaw)
        yield waypoint("move", position + approach * up, quat, False)
        yield waypoint("place", position, quat, True, ignore_collisions=True)
