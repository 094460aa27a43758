"""push_buttons: push one, two or three coloured buttons in the order the instruction names.

Three buttons stand on the table. Each is a square base plate in its colour (the colour the
instruction names) with a red cap on a short spring-loaded prismatic joint; a cap pushed down
past PRESS_THRESHOLD counts as pressed and turns green, as RLBench's buttons do (the colour
change goes through `Scene.set_color`, so frames rendered for earlier steps show it unlit).
"""

from __future__ import annotations

import itertools

import numpy as np
import pybullet as p

from sim.geometry import TABLE_HEIGHT, closest_grasp_yaw, quat_down, rotate_z
from sim.objects import COLOR_NAMES, COLORS, Link, Part, Placement, base_pose, joint_position, make_body, rgba
from sim.tasks.base import Task, waypoint

# RLBench's colours less the two a cap shows (red unpressed, lime pressed).
BUTTON_COLORS = tuple(c for c in COLOR_NAMES if c not in ("red", "lime"))
COLOR_PERMUTATIONS = list(itertools.permutations(BUTTON_COLORS, 3))
VARIATIONS = 50  # RLBench caps the 18 * 17 * 16 * 3 combinations at 50

FIRST_TEMPLATES = ("push the %s button", "press the %s button", "push down the button with the %s base")
NEXT_TEMPLATES = (", then push the %s button", ", then press the %s button", ", then the %s one")
PARAPHRASE_FIRST = (
    "could you hit the %s button",
    "I need the %s button pressed",
    "press down on the %s button",
)
PARAPHRASE_NEXT = (", and after that the %s one", ", followed by the %s button", " and next the %s button")

PLATE_HALF = (0.035, 0.035, 0.008)  # the coloured base plate (half extents)
PLATE_TOP = 2 * PLATE_HALF[2]  # in the button frame (z = 0 on the table)
CAP_RADIUS, CAP_HEIGHT = 0.02, 0.022
CAP_GAP = 0.003  # between the cap's bottom and the plate top at rest
CAP_TOP = PLATE_TOP + CAP_GAP + CAP_HEIGHT  # in the button frame, at rest
TRAVEL = 0.014  # the cap's joint runs from -TRAVEL (pushed in) to 0 (up)
PRESS_THRESHOLD = 0.006  # pushed down further than this counts as pressed
# How far the expert aims to push: the arm stops ~2 mm short of its target, which leaves
# 8-9.5 mm, past the threshold and short of the stop.
PRESS_DEPTH = 0.011
SPRING_FORCE = 3.0  # N: the position motor that brings the cap back up
LIT_COLOR = "lime"  # RLBench's pressed green, (0, 1, 0)

FINGERTIP_BELOW_TCP = 0.008  # closed Panda fingertips reach this far below the TCP (measured)
APPROACH_HEIGHT = 0.06  # above the cap top for the approach


class PushButtons(Task):
    name = "push_buttons"
    templates = FIRST_TEMPLATES + NEXT_TEMPLATES
    paraphrases = PARAPHRASE_FIRST + PARAPHRASE_NEXT
    colors = {
        name: COLORS[name] for name in BUTTON_COLORS
    }  # the plates under the buttons (red caps and the pressed lime stay)

    @classmethod
    def variation_count(cls) -> int:
        return VARIATIONS

    @classmethod
    def button_colors(cls, variation: int) -> tuple[str, str, str]:
        """The three colours on the table; the first `presses(variation)` are pushed, in order."""
        return COLOR_PERMUTATIONS[variation // 3]

    @classmethod
    def presses(cls, variation: int) -> int:
        return 1 + variation % 3

    @classmethod
    def variation_words(cls, variation: int) -> tuple:
        return cls.button_colors(variation)[: cls.presses(variation)]

    @classmethod
    def instructions(cls, variation: int) -> list[str]:
        return cls._chain(FIRST_TEMPLATES, NEXT_TEMPLATES, variation)

    @classmethod
    def paraphrased(cls, variation: int) -> list[str]:
        return cls._chain(PARAPHRASE_FIRST, PARAPHRASE_NEXT, variation)

    @classmethod
    def _chain(cls, heads: tuple[str, ...], tails: tuple[str, ...], variation: int) -> list[str]:
        # Head k for the first button goes with continuation k for the others.
        cls.check_variation(variation)
        first, *rest = cls.variation_words(variation)
        return [head % first + "".join(tail % color for color in rest) for head, tail in zip(heads, tails)]

    def build(self) -> None:
        rng = self.rng
        self.yaw = float(rng.uniform(-np.pi, np.pi))
        center = np.array([rng.uniform(0.10, 0.22), rng.uniform(-0.10, 0.10)])
        # Spread in the layout frame; the spacing keeps plates apart at any yaw.
        placement = Placement((-0.13, -0.09), (0.13, 0.09))
        self.colors = self.button_colors(self.variation)
        self.targets = list(self.colors[: self.presses(self.variation)])
        self.buttons: dict[str, int] = {}
        self.names: dict[str, str] = {}
        spots = placement.sample_many(rng, [0.055] * len(self.colors))
        for color, local in zip(self.colors, spots):
            xy = center + rotate_z((*local, 0.0), self.yaw)[:2]
            self.names[color] = f"{color}_button"
            self.buttons[color] = self.scene.add(self.names[color], self._make_button(xy, color))
        self.pressed: list[str] = []
        self.scene.step_hooks.append(self._watch_buttons)

    def _make_button(self, xy, color: str) -> int:
        c = self.client
        cap = Link(
            Part("cylinder", (CAP_RADIUS, CAP_HEIGHT), rgba("red"), offset=(0.0, 0.0, CAP_HEIGHT / 2)),
            mass=0.02,
            joint="prismatic",
            axis=(0.0, 0.0, 1.0),
            origin=(0.0, 0.0, PLATE_TOP + CAP_GAP),
            limits=(-TRAVEL, 0.0),
            name="cap",
        )
        body = make_body(
            c,
            Part("box", PLATE_HALF, rgba(color), offset=(0.0, 0.0, PLATE_HALF[2])),
            (*xy, TABLE_HEIGHT),
            self.yaw,
            links=[cap],
        )
        # The spring: a weak position motor pulls the cap back up; the arm easily overpowers it.
        p.setJointMotorControl2(
            body, 0, p.POSITION_CONTROL, targetPosition=0.0, force=SPRING_FORCE, physicsClientId=c
        )
        return body

    def _cap_depth(self, color: str) -> float:
        return -joint_position(self.client, self.buttons[color], 0)

    def _watch_buttons(self) -> None:
        """After every physics step: note each button's first press, in order, and light it."""
        for color in self.buttons:
            if color not in self.pressed and self._cap_depth(color) > PRESS_THRESHOLD:
                self.pressed.append(color)
                self.scene.set_color(self.names[color], 0, LIT_COLOR)

    def success(self) -> bool:
        # The named buttons pressed in that order, and no other button.
        return self.pressed == self.targets

    def expert(self):
        # Square to the plates, at the wrist yaw nearest the current one.
        quat = quat_down(closest_grasp_yaw(self.yaw, self.gripper_yaw()))
        for color in self.targets:
            position, _ = base_pose(self.client, self.buttons[color])
            top = position + np.array([0.0, 0.0, CAP_TOP + FINGERTIP_BELOW_TCP])  # fingertips on the cap
            above = top + np.array([0.0, 0.0, APPROACH_HEIGHT])
            # The gripper closes above the first button: the fingers pressed together push the cap.
            yield waypoint("approach", above, quat, False)
            # RLBench's two waypoints a button: above it, pressed; the next approach leaves the cap.
            yield waypoint(
                "press", top - np.array([0.0, 0.0, PRESS_DEPTH]), quat, False, ignore_collisions=True
            )
