"""turn_tap: turn the left or the right tap of a faucet by a quarter turn and more.

The faucet is a base plate with a central column and spout pointing at the robot, and two
tap levers on pedestals left and right of it, each on a revolute joint about the vertical.
"Left" is the robot's left (+y of the faucet, whose spout faces the robot). The expert grips
the named lever top-down over its axis and turns the gripper yaw by 100 degrees while holding
it (RLBench's two waypoints: to the handle, turned).
"""

from __future__ import annotations

import numpy as np

from sim.geometry import TABLE_HEIGHT, closest_grasp_yaw, quat_down, yaw_of
from sim.objects import Link, Part, joint_position, link_pose, make_body, rgba
from sim.tasks.base import Task, waypoint

TAPS = ("left", "right")
TAP_Y = {"left": 0.11, "right": -0.11}  # each tap's axis in the faucet frame
BASE_HALF = (0.04, 0.15, 0.01)  # the plate on the table
PEDESTAL = (0.009, 0.10)  # radius, height: thin, so the closing fingers pass beside it
LEVER_HALF = (0.045, 0.011, 0.012)  # along the lever, across it (the grip), height
TAP_LIMIT = 2.6  # the joint turns either way up to this (rad)
TURNED = 1.57  # success: the named tap turned further than this from where it started
TURN = np.radians(100.0)  # how far the expert turns the gripper
GRASP_DEPTH = 0.004  # the TCP this far above the lever's centre: fingertips stay above the pedestal

BODY_COLOR = rgba("silver")
LEVER_COLOR = rgba("blue")  # stands out from the silver body, the table and the white arm


class TurnTap(Task):
    name = "turn_tap"
    variation_names = TAPS
    templates = (
        "turn %s tap",
        "rotate the %s tap",
        "grasp the %s tap and turn it",
    )
    paraphrases = (
        "twist the %s tap",
        "could you turn the %s faucet",
        "give the %s tap a turn",
    )

    def build(self) -> None:
        rng = self.rng
        # Turned at most +-pi/4 so that the left tap stays on the robot's left.
        self.yaw = float(rng.uniform(-np.pi / 4, np.pi / 4))
        center = np.array([rng.uniform(0.12, 0.28), rng.uniform(-0.15, 0.15)])
        top = BASE_HALF[2]  # the plate's top in the base frame
        links = [
            Link(Part("cylinder", (0.02, 0.08), BODY_COLOR), origin=(0.0, 0.0, top + 0.04)),  # column
            Link(Part("box", (0.045, 0.012, 0.01), BODY_COLOR), origin=(-0.045, 0.0, top + 0.07)),  # spout
        ]
        self.tap_joints: dict[str, int] = {}
        for tap, y in TAP_Y.items():
            links.append(Link(Part("cylinder", PEDESTAL, BODY_COLOR), origin=(0.0, y, top + PEDESTAL[1] / 2)))
            self.tap_joints[tap] = len(links)
            links.append(
                Link(
                    Part("box", LEVER_HALF, LEVER_COLOR),
                    mass=0.05,
                    joint="revolute",
                    axis=(0.0, 0.0, 1.0),
                    origin=(0.0, y, top + PEDESTAL[1] + LEVER_HALF[2]),
                    limits=(-TAP_LIMIT, TAP_LIMIT),
                    friction=0.3,
                    name=f"{tap}_tap",
                )
            )
        self.faucet = self.scene.add(
            "faucet",
            make_body(
                self.client,
                Part("box", BASE_HALF, BODY_COLOR),
                (*center, TABLE_HEIGHT + BASE_HALF[2]),
                self.yaw,
                links=links,
            ),
            graspable=True,
        )
        self.start_angle = {tap: self.angle(tap) for tap in TAPS}

    def angle(self, tap: str) -> float:
        return joint_position(self.client, self.faucet, self.tap_joints[tap])

    def success(self) -> bool:
        tap = TAPS[self.variation]
        return bool(abs(self.angle(tap) - self.start_angle[tap]) > TURNED)

    def expert(self):
        lever = self.tap_joints[TAPS[self.variation]]
        position, quaternion = link_pose(self.client, self.faucet, lever)
        # The fingers close across the lever; of the two equal grips take the one nearest the
        # home yaw, then turn back across zero so the wrist stays well inside its limits.
        yaw = closest_grasp_yaw(yaw_of(quaternion), 0.0, np.pi)
        turned_yaw = yaw - TURN if yaw > 0 else yaw + TURN
        grasp = position + np.array([0.0, 0.0, GRASP_DEPTH])
        # RLBench's two waypoints: on the handle (the motion layer comes down onto it from above
        # when the straight path is blocked), then turned. Turning about the TCP, which sits on
        # the tap's axis, turns the lever with it.
        yield waypoint("grasp", grasp, quat_down(yaw), False)
        yield waypoint("rotate", grasp, quat_down(turned_yaw), False, ignore_collisions=True)
