"""meat_off_grill: take the chicken or the steak off the grill and set it down beside it."""

from __future__ import annotations

import numpy as np

from sim.geometry import TABLE_HEIGHT, closest_grasp_yaw, rotate_z, yaw_of
from sim.objects import Link, Part, base_pose, make_body, rgba
from sim.tasks.base import Task

MEATS = ("chicken", "steak")
GRILL_HALF = (0.11, 0.16, 0.04)  # the grill box; meats lie on its top, along its y axis
GRILL_TOP = TABLE_HEIGHT + 2 * GRILL_HALF[2]
MEAT_SLOTS = {"chicken": 0.07, "steak": -0.07}  # y of each meat in the grill frame


class MeatOffGrill(Task):
    name = "meat_off_grill"
    variation_names = MEATS
    templates = (
        "take the %s off the grill",
        "pick up the %s and place it next to the grill",
        "remove the %s from the grill and set it down to the side",
    )
    paraphrases = (
        "get the %s off the grill",
        "lift the %s from the grill and put it beside it",
        "the %s should not stay on the grill",
    )

    def build(self) -> None:
        c, rng = self.client, self.rng
        self.yaw = float(rng.uniform(-np.pi / 6, np.pi / 6))
        self.center = np.array([rng.uniform(0.12, 0.26), rng.uniform(-0.12, 0.12)])
        grate = [
            Link(
                Part("box", (GRILL_HALF[0] * 0.95, 0.004, 0.003), rgba((0.15, 0.15, 0.15))),
                origin=(0.0, y, GRILL_HALF[2] + 0.002),
            )
            for y in np.linspace(-0.13, 0.13, 7)
        ]
        self.grill = self.scene.add(
            "grill",
            make_body(
                c,
                Part("box", GRILL_HALF, rgba((0.25, 0.25, 0.28))),
                (*self.center, TABLE_HEIGHT + GRILL_HALF[2]),
                self.yaw,
                links=grate,
            ),
        )
        self.meats = {}
        for meat, slot_y in MEAT_SLOTS.items():
            xy = self.center + rotate_z((rng.uniform(-0.02, 0.02), slot_y, 0.0), self.yaw)[:2]
            meat_yaw = self.yaw + float(rng.uniform(-0.3, 0.3))
            if meat == "chicken":
                part = Part("cylinder", (0.026, 0.05), rgba((0.85, 0.62, 0.35)))
                z = GRILL_TOP + 0.025 + 0.004
            else:
                part = Part("box", (0.045, 0.028, 0.016), rgba((0.45, 0.08, 0.06)))
                z = GRILL_TOP + 0.016 + 0.004
            self.meats[meat] = self.scene.add(
                meat, make_body(c, part, (*xy, z), meat_yaw, base_mass=0.1), graspable=True
            )
        self.target = MEATS[self.variation]
        # Beside the grill, on the side away from the robot's reach limit.
        side = 1.0 if self.center[1] < 0 else -1.0
        self.place_xy = self.center + rotate_z((0.0, side * (GRILL_HALF[1] + 0.1), 0.0), self.yaw)[:2]

    def _in_grill_frame(self, position) -> np.ndarray:
        return rotate_z(np.asarray(position) - np.array([*self.center, 0.0]), -self.yaw)

    def success(self) -> bool:
        position, _ = base_pose(self.client, self.meats[self.target])
        local = self._in_grill_frame(position)
        off_grill = abs(local[0]) > GRILL_HALF[0] + 0.01 or abs(local[1]) > GRILL_HALF[1] + 0.01
        on_table = position[2] < TABLE_HEIGHT + 0.05
        return bool(off_grill and on_table and self.nothing_grasped())

    def expert(self):
        body = self.meats[self.target]
        position, quaternion = base_pose(self.client, body)
        yaw = closest_grasp_yaw(yaw_of(quaternion), self.gripper_yaw(), np.pi)
        grasp_z = position[2] + (0.005 if self.target == "chicken" else 0.0)
        yield from self.pick((position[0], position[1], grasp_z), yaw, lift=0.14)
        height = grasp_z - GRILL_TOP + 0.004  # the grasp point's height above what the meat rests on
        yield from self.place((*self.place_xy, TABLE_HEIGHT + height + 0.005), yaw)
