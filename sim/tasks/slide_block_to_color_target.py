"""slide_block_to_color_target: push the block onto the green, blue, pink or yellow square.

The PerAct fork of RLBench: one block and four coloured square targets flat on the table. Here
the targets lie in a plus around the block's start, at random distances, in a random colour
order, with the whole layout turned by a random yaw.
"""

from __future__ import annotations

import numpy as np

from sim.geometry import TABLE_HEIGHT, closest_grasp_yaw, quat_down, rotate_z
from sim.objects import COLORS, Part, base_pose, make_body, rgba
from sim.tasks.base import Task, waypoint

TARGET_COLORS = {
    "green": COLORS["green"],
    "blue": COLORS["blue"],
    "pink": (1.0, 0.6, 0.75),  # not one of RLBench's 20 colours
    "yellow": COLORS["yellow"],
}
TARGET_NAMES = tuple(TARGET_COLORS)
BLOCK_HALF = 0.025  # a 5 cm cube
BLOCK_COLOR = (0.9, 0.15, 0.1)  # reddish: none of the target colours
TARGET_HALF = 0.045  # 9 cm squares
TARGET_THICKNESS = 0.001
TARGET_DISTANCE = (0.12, 0.15)  # block start to a target's centre
# The closed fingers, seen from above: about 3 cm along the TCP x axis, 6 cm across it (the
# broad side). The expert pushes along TCP x so the broad side meets the block.
FINGER_HALF_DEPTH = 0.015
PUSH_HEIGHT = 0.02  # TCP above the table while pushing: the fingertips (1.1 cm below it) clear the table
HOVER = 0.1  # TCP height above the table when moving to and from a push
PRE_PUSH_GAP = 0.02  # free space between the fingers and the block's corner before a push
DONE_RADIUS = 0.02  # a push that leaves the block centre this close to the target centre needs no correction
MAX_PUSHES = 3


class SlideBlockToColorTarget(Task):
    name = "slide_block_to_color_target"
    variation_names = TARGET_NAMES
    colors = TARGET_COLORS  # the four target plates
    templates = (
        "slide the block to %s target",
        "slide the block onto the %s square",
        "push the block until it is sitting on top of the %s target",
        "slide the block towards the %s plane",
        "cover the %s target with the block by pushing the block in its direction",
    )
    paraphrases = (
        "push the block over to the %s square",
        "move the block so that it covers the %s target",
        "nudge the block onto the %s patch",
    )

    def build(self) -> None:
        c, rng = self.client, self.rng
        self.yaw = float(rng.uniform(-np.pi, np.pi))
        center = np.array([rng.uniform(0.12, 0.24), rng.uniform(-0.1, 0.1)])
        self.targets: dict[str, np.ndarray] = {}
        for slot, color in enumerate(rng.permutation(TARGET_NAMES)):
            distance = rng.uniform(*TARGET_DISTANCE)
            xy = center + rotate_z((distance, 0.0, 0.0), self.yaw + slot * np.pi / 2)[:2]
            self.targets[str(color)] = xy
            # A flat plate without collision: the block slides over its neighbours' edges freely.
            plate = Part(
                "box",
                (TARGET_HALF, TARGET_HALF, TARGET_THICKNESS / 2),
                rgba(TARGET_COLORS[color]),
                collide=False,
            )
            self.scene.add(
                f"{color}_target", make_body(c, plate, (*xy, TABLE_HEIGHT + TARGET_THICKNESS / 2), self.yaw)
            )
        block_yaw = self.yaw + float(rng.uniform(-np.pi / 4, np.pi / 4))
        self.block = self.scene.add(
            "block",
            make_body(
                c,
                Part("box", (BLOCK_HALF,) * 3, rgba(BLOCK_COLOR)),
                (*center, TABLE_HEIGHT + BLOCK_HALF + 0.001),
                block_yaw,
                base_mass=0.1,
                lateral_friction=0.6,
            ),
        )
        self.goal_xy = self.targets[TARGET_NAMES[self.variation]]

    def success(self) -> bool:
        position, _ = base_pose(self.client, self.block)
        local = rotate_z(np.r_[position[:2] - self.goal_xy, 0.0], -self.yaw)
        on_target = bool(np.all(np.abs(local[:2]) <= TARGET_HALF))
        on_table = position[2] < TABLE_HEIGHT + BLOCK_HALF + 0.01
        return bool(on_target and on_table)

    def expert(self):
        for push in range(MAX_PUSHES):
            # Re-plan from the block's live pose: a push can leave it short, aside or turned.
            block_xy = base_pose(self.client, self.block)[0][:2]
            to_goal = self.goal_xy - block_xy
            distance = float(np.linalg.norm(to_goal))
            if push > 0 and distance < DONE_RADIUS:
                break
            yield from self._push(block_xy, to_goal / distance, "approach" if push == 0 else "move")

    def _push(self, block_xy, direction, phase: str):
        """Fingers behind the block on the far side from the goal, slide it to the goal, back off."""
        heading = float(np.arctan2(direction[1], direction[0]))
        # Push along TCP x (the fingers' broad side forward). Of the two such yaws take the one
        # nearer the home yaw 0: within +-90 deg the last joint stays well inside its limits.
        quat = quat_down(closest_grasp_yaw(heading, 0.0, np.pi))
        behind = BLOCK_HALF * np.sqrt(2) + FINGER_HALF_DEPTH + PRE_PUSH_GAP  # clears the block at any yaw
        start = block_xy - behind * direction
        # The gripper closes at the first hover point and stays closed.
        yield waypoint(phase, (*start, TABLE_HEIGHT + HOVER), quat, False)
        yield waypoint(phase, (*start, TABLE_HEIGHT + PUSH_HEIGHT), quat, False)
        # The block ends up face-on to the fingers, its centre half a block ahead of them.
        end = self.goal_xy - (BLOCK_HALF + FINGER_HALF_DEPTH) * direction
        yield waypoint("push", (*end, TABLE_HEIGHT + PUSH_HEIGHT), quat, False, ignore_collisions=True)
        # Back off and up, so the next approach neither drags nor knocks the block.
        back = end - PRE_PUSH_GAP * direction
        yield waypoint("retreat", (*back, TABLE_HEIGHT + HOVER), quat, False, ignore_collisions=True)
