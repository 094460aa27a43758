"""Two probe tasks for `experact bench grounding`: can the policy pick its target by the words?

Not among the paper's eight: each is one keyframe, so all that is asked is where the first
action goes, and only the instruction says which of the coloured blocks it is about.

- `reach_named_block` (direct): 3 to 5 blocks of distinct colours; the instruction names one, the
  keyframe is just above it.
- `reach_behind_block` (relational): two blocks and two flat targets, four distinct colours; the
  instruction names a block and a target, the keyframe is behind that block on the line away
  from that target, where slide_block_to_color_target's push starts. Both words set it.
"""

from __future__ import annotations

import itertools

import numpy as np

from sim.geometry import TABLE_HEIGHT, closest_grasp_yaw, quat_down, yaw_of
from sim.objects import COLOR_NAMES, COLORS, Part, base_pose, make_body, rgba
from sim.tasks.base import NotInLayoutError, Task, sample_layout, waypoint

BLOCK_HALF = 0.025  # 5 cm cubes, as the eight tasks' blocks
ABOVE = 0.05  # the direct keyframe: the TCP this far above the block's top
TARGET_HALF = 0.04
BEHIND = BLOCK_HALF * np.sqrt(2) + 0.035  # the relational keyframe's distance from the block's centre
HOVER = 0.06  # its height above the table
DONE_RADIUS = 0.02  # the TCP this close to the keyframe counts as there
COLOR_PAIRS = list(itertools.permutations(range(len(COLOR_NAMES)), 2))  # (block, target) colour indices


class _Blocks(Task):
    """Shared: paint and place blocks (and flat targets) at reachable spots; the keyframe is `self.goal`."""

    colors = dict(COLORS)
    goal: np.ndarray

    def _block(self, color: str, xy, yaw: float) -> int:
        return self.scene.add(
            f"{color}_block",
            make_body(
                self.client,
                Part("box", (BLOCK_HALF,) * 3, rgba(color)),
                (*xy, TABLE_HEIGHT + BLOCK_HALF + 0.001),
                yaw,
                base_mass=0.1,
            ),
        )

    def _target(self, color: str, xy, yaw: float) -> int:
        plate = Part("box", (TARGET_HALF, TARGET_HALF, 0.0005), rgba(color), collide=False)
        return self.scene.add(
            f"{color}_target", make_body(self.client, plate, (*xy, TABLE_HEIGHT + 0.0005), yaw)
        )

    def _others(self, exclude: set[str], count: int) -> list[str]:
        pool = [name for name in COLOR_NAMES if name not in exclude]
        return [pool[i] for i in self.rng.choice(len(pool), size=count, replace=False)]

    def candidates(self) -> list[tuple[str, np.ndarray]]:
        """(block, keyframe) for every block (direct) or block and target (relational) the words
        could name here, the named one first (its keyframe `self.goal`): the bench tells a wrong
        choice from an imprecise one by the keyframes, and a wrong block from a wrong side of the
        right one by the blocks."""
        raise NotImplementedError

    def success(self) -> bool:
        return bool(np.linalg.norm(self.scene.robot.tcp_pose()[0] - self.goal) < DONE_RADIUS)


class ReachNamedBlock(_Blocks):
    name = "reach_named_block"
    variation_names = COLOR_NAMES
    templates = ("move above the %s block", "go to the %s cube", "reach for the %s block")
    # a layout partner is the same blocks with another of them named: the words are all that differ
    partners_by_name = True

    def build(self) -> None:
        first = self.variation_names[self.layout_variation]
        count = int(self.rng.integers(3, 6))
        colors = [first, *self._others({first}, count - 1)]
        self.painted = tuple(colors)
        named = self.variation_names[self.variation]
        if named not in colors:
            raise NotInLayoutError(f"{self.name} variation {self.variation} names {named}, not on the table")
        yaw, spots = sample_layout(self.rng, [0.055] * count, ((-0.14, -0.14), (0.14, 0.14)), np.pi)
        self.blocks = {
            c: self._block(c, xy, yaw + float(self.rng.uniform(-0.6, 0.6))) for c, xy in zip(colors, spots)
        }
        self.named = named
        self.goal = self._above(named)

    def _above(self, color: str) -> np.ndarray:
        position, _ = base_pose(self.client, self.blocks[color])
        return position + np.array([0.0, 0.0, BLOCK_HALF + ABOVE])

    def candidates(self) -> list[tuple[str, np.ndarray]]:
        return [(self.named, self.goal)] + [(c, self._above(c)) for c in self.blocks if c != self.named]

    def expert(self):
        _, quat = base_pose(self.client, self.blocks[self.named])
        yield waypoint(
            "approach", self.goal, quat_down(closest_grasp_yaw(yaw_of(quat), self.gripper_yaw())), True
        )


class ReachBehindBlock(_Blocks):
    name = "reach_behind_block"
    templates = (
        "push the %s block toward the %s target",
        "slide the %s cube to the %s square",
        "move the %s block onto the %s target",
    )

    partners_by_name = True  # the same two blocks and two targets, another block or target named

    @classmethod
    def variation_count(cls) -> int:
        return len(COLOR_PAIRS)

    @classmethod
    def variation_words(cls, variation: int) -> tuple:
        block, target = COLOR_PAIRS[variation]
        return COLOR_NAMES[block], COLOR_NAMES[target]

    def partner_candidates(self) -> list[int]:
        index = COLOR_NAMES.index
        return [
            COLOR_PAIRS.index((index(b), index(t))) for b in self.block_colors for t in self.target_colors
        ]

    def build(self) -> None:
        first_block, first_target = self.variation_words(self.layout_variation)
        other_block, other_target = self._others({first_block, first_target}, 2)
        self.block_colors, self.target_colors = (first_block, other_block), (first_target, other_target)
        block, target = self.variation_words(self.variation)
        if block not in self.block_colors or target not in self.target_colors:
            raise NotInLayoutError(
                f"{self.name} variation {self.variation} names the {block} block and the "
                f"{target} target, not both on the table"
            )
        yaw, spots = sample_layout(self.rng, [0.06] * 4, ((-0.16, -0.16), (0.16, 0.16)), np.pi)
        blocks = {first_block: spots[0], other_block: spots[1]}
        targets = {first_target: spots[2], other_target: spots[3]}
        self.blocks = {
            c: self._block(c, xy, yaw + float(self.rng.uniform(-0.6, 0.6))) for c, xy in blocks.items()
        }
        for color, xy in targets.items():
            self._target(color, xy, yaw)
        self.spots = blocks, targets
        self.goal, self.heading = self._behind(block, target)

    def _behind(self, block: str, target: str) -> tuple[np.ndarray, float]:
        """The keyframe behind `block` on the line away from `target`, and the push's heading."""
        blocks, targets = self.spots
        away = np.asarray(blocks[block]) - np.asarray(targets[target])
        away /= np.linalg.norm(away)
        heading = float(np.arctan2(-away[1], -away[0]))
        return np.array([*(np.asarray(blocks[block]) + BEHIND * away), TABLE_HEIGHT + HOVER]), heading

    def candidates(self) -> list[tuple[str, np.ndarray]]:
        named = self.variation_words(self.variation)
        return [(named[0], self.goal)] + [
            (b, self._behind(b, t)[0])
            for b in self.block_colors
            for t in self.target_colors
            if (b, t) != named
        ]

    def expert(self):
        quat = quat_down(closest_grasp_yaw(self.heading, 0.0, np.pi))
        yield waypoint("approach", self.goal, quat, True)
