"""open_drawer: pull the bottom, middle or top drawer of a cabinet open by its handle.

The cabinet stands on a plinth on the robot's left, its front facing the robot's right. Each
drawer is a box on a prismatic joint that slides out along the cabinet's -x axis, with a
horizontal bar handle on two posts. The expert grips the named handle with the hand horizontal (fingers closing up and
down on the bar), pulls it straight out along the drawer's axis
(RLBench's three waypoints: in front of the handle, on it, pulled).
"""

from __future__ import annotations

import numpy as np

from sim.geometry import TABLE_HEIGHT, quat_facing, rotate_z
from sim.objects import Link, Part, joint_position, link_pose, make_body, rgba
from sim.tasks.base import Task, waypoint

DRAWERS = ("bottom", "middle", "top")
CABINET_HALF = (0.12, 0.15, 0.19)  # the carcass box, standing on the table
PLINTH = 0.08  # below the bottom drawer: the horizontal hand (0.21 m tall) clears the table
DRAWER_PITCH = 0.10  # height of each drawer slot
DRAWER_HALF = (0.11, 0.135, 0.045)
DRAWER_PROUD = 0.005  # the drawer front stands this far out of the carcass
DRAWER_TRAVEL = 0.22  # the joint limit
OPEN_THRESHOLD = 0.15  # success: the named drawer pulled out further than this
HANDLE_STANDOFF = 0.035  # bar centre in front of the drawer front
HANDLE_HALF = (0.008, 0.05, 0.008)
PULL = 0.20  # how far the expert pulls
PREGRASP = 0.10  # approach distance in front of the handle

CABINET_COLOR = rgba((0.4, 0.24, 0.12))
DRAWER_COLOR = rgba((0.93, 0.9, 0.82))  # cream fronts: distinct from the wooden table and carcass
HANDLE_COLOR = rgba((0.15, 0.15, 0.15))


def _drawer_z(index: int) -> float:
    """Centre height of drawer `index` (0 = bottom) in the carcass frame."""
    return -CABINET_HALF[2] + PLINTH + DRAWER_PITCH * (index + 0.5)


class OpenDrawer(Task):
    name = "open_drawer"
    variation_names = DRAWERS
    templates = (
        "open the %s drawer",
        "grip the %s handle and pull the %s drawer open",
        "slide the %s drawer open",
    )
    paraphrases = (
        "could you pull the %s drawer open",
        "I want the %s drawer opened",
        "pull on the handle of the %s drawer until it comes out",
    )

    def build(self) -> None:
        rng = self.rng
        # The cabinet stands on the robot's left with its drawers facing -y: the Panda cannot
        # point its hand horizontally forward this low, but it reaches sideways well. RLBench
        # turns the layout within +-pi/8. `yaw` is the direction into the cabinet.
        self.yaw = float(np.pi / 2 + rng.uniform(-np.pi / 8, np.pi / 8))
        handle_xy = np.array([rng.uniform(0.03, 0.10), rng.uniform(0.14, 0.22)])
        depth = CABINET_HALF[0] + DRAWER_PROUD + HANDLE_STANDOFF  # cabinet centre behind the handles
        self.center = handle_xy + depth * np.array([np.cos(self.yaw), np.sin(self.yaw)])
        links: list[Link] = []
        self.drawer_joints: list[int] = []
        self.handle_links: list[int] = []
        front = -DRAWER_HALF[0]  # the drawer front in the drawer's own frame
        drawer_x = (
            -CABINET_HALF[0] - DRAWER_PROUD + DRAWER_HALF[0]
        )  # drawer centre in the carcass frame, closed
        for index in range(len(DRAWERS)):
            self.drawer_joints.append(len(links))
            links.append(
                Link(
                    Part("box", DRAWER_HALF, DRAWER_COLOR),
                    mass=0.3,
                    joint="prismatic",
                    axis=(-1.0, 0.0, 0.0),
                    origin=(drawer_x, 0.0, _drawer_z(index)),
                    limits=(0.0, DRAWER_TRAVEL),
                    friction=1.0,
                    name=f"{DRAWERS[index]}_drawer",
                )
            )
            drawer = self.drawer_joints[-1]
            for post_y in (-0.04, 0.04):
                links.append(
                    Link(
                        Part("box", (HANDLE_STANDOFF / 2, 0.006, 0.006), HANDLE_COLOR),
                        parent=drawer,
                        origin=(front - HANDLE_STANDOFF / 2, post_y, 0.0),
                    )
                )
            self.handle_links.append(len(links))
            links.append(
                Link(
                    Part("box", HANDLE_HALF, HANDLE_COLOR),
                    parent=drawer,
                    origin=(front - HANDLE_STANDOFF, 0.0, 0.0),
                    name=f"{DRAWERS[index]}_handle",
                )
            )
        # The drawer and handle links overlap the carcass; links of one body do not collide.
        self.cabinet = self.scene.add(
            "cabinet",
            make_body(
                self.client,
                Part("box", CABINET_HALF, CABINET_COLOR),
                (*self.center, TABLE_HEIGHT + CABINET_HALF[2]),
                self.yaw,
                links=links,
            ),
            graspable=True,
        )

    def opening(self, index: int) -> float:
        return joint_position(self.client, self.cabinet, self.drawer_joints[index])

    def success(self) -> bool:
        return bool(self.opening(self.variation) > OPEN_THRESHOLD)

    def _handle_position(self) -> np.ndarray:
        """The named handle's bar centre in the world, as it is now."""
        return link_pose(self.client, self.cabinet, self.handle_links[self.variation])[0]

    def expert(self):
        inward = rotate_z((1.0, 0.0, 0.0), self.yaw)  # into the cabinet; the drawer slides out along -inward
        quat = quat_facing(self.yaw, fingers_vertical=True)
        yield waypoint("approach", self._handle_position() - PREGRASP * inward, quat, True)
        yield waypoint("grasp", self._handle_position(), quat, False, ignore_collisions=True)
        # Pull straight out along the drawer's axis; the handle moves with the hand.
        # RLBench's three waypoints end here, the handle still held: the drawer is open.
        yield waypoint("pull", self._handle_position() - PULL * inward, quat, False, ignore_collisions=True)
