"""stack_blocks: stack 2, 3 or 4 blocks of the named colour on the target area.

Variation v (60 = 20 colours x 3 counts), as RLBench's `init_episode` maps it
(`color_index = int(index / MAX_STACKED_BLOCKS)`, `blocks_to_stack = 2 + index % 3`):
colour COLOR_NAMES[v // 3], count 2 + v % 3. Four blocks of that colour lie on the table
with four distractors (two each of two other colours) and a thin square target area.
"""

from __future__ import annotations

import numpy as np

from sim.geometry import TABLE_HEIGHT, closest_grasp_yaw, rotate_z, yaw_of
from sim.objects import COLOR_NAMES, COLORS, Part, Placement, base_pose, make_body, rgba
from sim.tasks.base import Task

COUNTS = (2, 3, 4)
TARGET_BLOCKS = 4
DISTRACTORS_PER_COLOR = 2
BLOCK_HALF = 0.0225  # 4.5 cm cubes: the open gripper (8 cm) closes on them with room to spare
AREA_HALF = 0.045  # the target area, a 9 cm square plate
AREA_THICKNESS = 0.002
AREA_TOP = TABLE_HEIGHT + AREA_THICKNESS
AREA_COLOR = (0.9, 0.85, 0.7)  # a pale plate: no block colour, stands out on the wooden table
# Placement radii: a block keeps the open fingers (4 cm + 1 cm finger each side) off its neighbours.
BLOCK_RADIUS = 0.045
AREA_RADIUS = 0.075
FOOTPRINT_MARGIN = 0.01  # a block centre may overhang the area's edge by this much
LEVEL_TOLERANCE = 0.012  # |z - expected level height| for a block to count as stacked
PLACE_CLEARANCE = 0.004  # a placed block is released this far above what it lands on


class StackBlocks(Task):
    name = "stack_blocks"
    colors = COLORS  # the target blocks and the distractors
    templates = (
        "stack %d %s blocks",
        "place %d of the %s cubes on top of each other",
        "pick up and set down %d %s blocks on top of each other",
        "build a tall tower out of %d %s cubes",
        "arrange %d %s blocks in a vertical stack on the table top",
        "set %d %s cubes on top of each other",
    )
    paraphrases = (
        "make a tower of %d %s blocks",
        "pile %d %s cubes up",
        "put %d %s blocks one on another",
    )

    @classmethod
    def variation_count(cls) -> int:
        return len(COLOR_NAMES) * len(COUNTS)

    @classmethod
    def variation_words(cls, variation: int) -> tuple:
        return (COUNTS[variation % len(COUNTS)], COLOR_NAMES[variation // len(COUNTS)])

    def partner_candidates(self) -> list[int]:
        """The scene is drawn from the colour alone: only its other counts can share it."""
        return [v for v in range(self.variation_count()) if self.variation_words(v)[1] == self.color]

    def build(self) -> None:
        c, rng = self.client, self.rng
        self.count, self.color = self.variation_words(self.variation)
        others = [name for name in COLOR_NAMES if name != self.color]
        distractor_colors = [others[i] for i in rng.choice(len(others), size=2, replace=False)]

        layout_yaw = float(rng.uniform(-np.pi, np.pi))
        placement = Placement(low=(0.0, -0.26), high=(0.36, 0.26))
        self.area_xy = placement.sample(rng, AREA_RADIUS)
        self.area_yaw = layout_yaw
        self.area = self.scene.add(
            "target_area",
            make_body(
                c,
                Part("box", (AREA_HALF, AREA_HALF, AREA_THICKNESS / 2), rgba(AREA_COLOR)),
                (*self.area_xy, TABLE_HEIGHT + AREA_THICKNESS / 2),
                layout_yaw,
            ),
        )

        colors = [self.color] * TARGET_BLOCKS + [
            name for name in distractor_colors for _ in range(DISTRACTORS_PER_COLOR)
        ]
        self.targets: list[int] = []
        self.distractors: list[int] = []
        counter: dict[str, int] = {}
        for color in colors:
            xy = placement.sample(rng, BLOCK_RADIUS)
            yaw = layout_yaw + float(rng.uniform(-np.pi / 4, np.pi / 4))
            body = make_body(
                c,
                Part("box", (BLOCK_HALF,) * 3, rgba(color)),
                (*xy, TABLE_HEIGHT + BLOCK_HALF + 0.001),
                yaw,
                base_mass=0.1,
            )
            kind = "target" if color == self.color else "distractor"
            counter[kind] = counter.get(kind, 0) + 1
            self.scene.add(f"{kind}_block_{counter[kind] - 1}", body, graspable=True)
            (self.targets if kind == "target" else self.distractors).append(body)

    # ----------------------------------------------------------------- success
    def _in_footprint(self, position) -> bool:
        local = rotate_z(np.r_[position[:2] - self.area_xy, 0.0], -self.area_yaw)
        return bool(np.all(np.abs(local[:2]) <= AREA_HALF + FOOTPRINT_MARGIN))

    def _stack(self) -> list[int]:
        """Target blocks on the area forming a tower from its surface up, bottom first."""
        positions = {body: base_pose(self.client, body)[0] for body in self.targets}
        on_area = sorted(
            (b for b, pos in positions.items() if self._in_footprint(pos)), key=lambda b: positions[b][2]
        )
        stack = []
        for level, body in enumerate(on_area):
            # Level k rests k blocks above the area's surface.
            if abs(positions[body][2] - (AREA_TOP + (2 * level + 1) * BLOCK_HALF)) > LEVEL_TOLERANCE:
                break
            stack.append(body)
        return stack

    def success(self) -> bool:
        return len(self._stack()) >= self.count and self.nothing_grasped()

    # ----------------------------------------------------------------- expert
    def expert(self):
        stacked: list[int] = []
        for _ in range(self.count):
            # The loose target block closest to the area (short carries, fewer blocks passed over).
            loose = [b for b in self.targets if b not in stacked]
            body = min(loose, key=lambda b: np.linalg.norm(base_pose(self.client, b)[0][:2] - self.area_xy))
            position, quaternion = base_pose(self.client, body)
            # Of a cube's four grasp yaws, the one nearest the home yaw 0 keeps the wrist mid-range.
            grasp_yaw = closest_grasp_yaw(yaw_of(quaternion), 0.0)
            yield from self.pick(position, grasp_yaw, lift=0.15 + 2 * BLOCK_HALF * len(stacked))
            yield from self._place_on_stack(body, stacked)
            stacked.append(body)

    def _place_on_stack(self, body: int, stacked: list[int]):
        """Lower the held block onto the top of the stack (or the bare area), squared to it."""
        if stacked:
            top_pos, top_quat = base_pose(self.client, stacked[-1])
            target_xy, target_yaw = top_pos[:2], yaw_of(top_quat)
            support_z = top_pos[2] + BLOCK_HALF
        else:
            target_xy, target_yaw, support_z = self.area_xy, self.area_yaw, AREA_TOP
        _, block_quat = base_pose(self.client, body)
        # Turn the wrist so the block's faces line up with the block below. A cube matches every
        # 90 deg, so take the wrist yaw nearest 0 that does it: the last joint stays mid-range.
        place_yaw = closest_grasp_yaw(self.gripper_yaw() + target_yaw - yaw_of(block_quat), 0.0)
        block_goal = np.array([*target_xy, support_z + BLOCK_HALF + PLACE_CLEARANCE])
        # No retreat after the release: the next approach is planned around the stack, so a block
        # takes five keyframes and a 4-block stack 20, within the 25-step limit.
        yield from self.place(self.tcp_for_held(body, block_goal, place_yaw), place_yaw)
