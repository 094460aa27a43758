"""light_bulb_in: take the bulb from the holder of the named colour and screw it into the lamp.

Two coloured holders (low boxes with a socket ring on top) each hold a bulb: a grey screw base
under a glass sphere. The lamp is a dark foot and column carrying a brass socket: a floor disc
inside a shallow ring of fixed links, wide enough that a bulb lowered a few millimetres off
its axis still drops in. The expert grasps the glass top-down, lifts the bulb, carries it
above the lamp, lowers it into the socket, screws it a quarter turn clockwise (seen from
above) while holding it, lets go and backs off.

The bulb lights when seated: its glass turns bright yellow through `Scene.set_color`, which
records the colour with every step, so demos re-rendered from their steps show the bulb lit
exactly when it was.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from sim.geometry import TABLE_HEIGHT, quat_yaw
from sim.objects import COLOR_NAMES, COLORS, Link, Part, base_pose, make_body, rgba
from sim.tasks.base import Task, sample_layout, two_colors

# The bulb, in its base frame (the centre of the screw base).
SCREW_RADIUS, SCREW_HEIGHT = 0.011, 0.02
GLASS_RADIUS, GLASS_CENTER = 0.02, 0.025  # the glass sphere's centre above the base frame
BULB_BOTTOM = -SCREW_HEIGHT / 2
SCREW_COLOR, GLASS_COLOR = (0.6, 0.6, 0.62), (0.93, 0.93, 0.88)
LIT_COLOR = (1.0, 0.95, 0.25)

# A socket: a ring of fixed boxes around a floor, shared by the holders and the lamp.
SOCKET_INNER, SOCKET_WALL, SOCKET_HEIGHT, SOCKET_SEGMENTS = 0.018, 0.005, 0.012, 8
HOLDER_HALF = (0.032, 0.032, 0.02)
LAMP_FOOT_HALF = (0.045, 0.045, 0.008)
LAMP_COLUMN = (0.012, 0.06)  # radius, height, on the foot
LAMP_CUP = (0.026, 0.01)  # radius, thickness: the socket's floor, on the column
LAMP_FLOOR = TABLE_HEIGHT + 2 * LAMP_FOOT_HALF[2] + LAMP_COLUMN[1] + LAMP_CUP[1]  # where the bulb stands
LAMP_COLOR, SOCKET_COLOR = (0.22, 0.22, 0.25), (0.8, 0.68, 0.35)

# Seated: the screw base inside the socket ring, standing on its floor, upright.
AXIS_TOLERANCE = 0.015
HEIGHT_TOLERANCE = (-0.005, 0.01)  # the bulb's bottom above the socket floor
TILT_TOLERANCE = 0.35  # radians

GRASP_YAW = np.pi / 4  # gripper yaw at the grasp; the twist turns it to -pi/4, well inside joint 7's range
TWIST = -np.pi / 2  # clockwise seen from above
PLACE_CLEARANCE = 0.003  # the bulb is screwed just above the floor, then dropped


def socket_ring(floor_z: float, color, parent: int = -1) -> list[Link]:
    """Wall segments standing on `floor_z` (in the parent's frame) around its z axis."""
    radius = SOCKET_INNER + SOCKET_WALL / 2
    half_length = radius * np.tan(np.pi / SOCKET_SEGMENTS) + SOCKET_WALL / 2  # segments meet at the corners
    links = []
    for k in range(SOCKET_SEGMENTS):
        angle = 2 * np.pi * k / SOCKET_SEGMENTS
        part = Part(
            "box",
            (SOCKET_WALL / 2, half_length, SOCKET_HEIGHT / 2),
            rgba(color),
            orientation=tuple(quat_yaw(angle)),
        )
        links.append(
            Link(
                part,
                parent=parent,
                origin=(radius * np.cos(angle), radius * np.sin(angle), floor_z + SOCKET_HEIGHT / 2),
            )
        )
    return links


class LightBulbIn(Task):
    name = "light_bulb_in"
    variation_names = COLOR_NAMES
    colors = COLORS  # the two holders
    partners_by_name = True
    templates = (
        "screw in the %s light bulb",
        "screw the light bulb from the %s holder into the lamp",
        "pick up the light bulb from the %s stand, lift it up to just above the lamp, then screw it down into "
        "the lamp in a clockwise fashion",
        "put the light bulb from the %s casing into the lamp",
    )
    paraphrases = (
        "take the bulb out of the %s holder and screw it into the lamp",
        "move the bulb from the %s stand to the lamp",
        "fit the bulb in the %s holder into the lamp",
    )

    def build(self) -> None:
        c, rng = self.client, self.rng
        (first_color, distractor_color), target_color = two_colors(self)

        # The layout turns freely about z; the lamp needs a little more room than a holder.
        yaw, (lamp_xy, *holder_xys) = sample_layout(
            rng, (0.07, 0.06, 0.06), ((-0.11, -0.14), (0.11, 0.14)), np.pi
        )

        self.lamp_xy = lamp_xy  # the lamp is static: its socket stays on this axis
        column_top = LAMP_FOOT_HALF[2] + LAMP_COLUMN[1]
        lamp_links = [
            Link(
                Part("cylinder", LAMP_COLUMN, rgba(LAMP_COLOR)),
                origin=(0.0, 0.0, LAMP_FOOT_HALF[2] + LAMP_COLUMN[1] / 2),
            ),
            Link(
                Part("cylinder", LAMP_CUP, rgba(SOCKET_COLOR)),
                origin=(0.0, 0.0, column_top + LAMP_CUP[1] / 2),
            ),
            *socket_ring(column_top + LAMP_CUP[1], SOCKET_COLOR),
        ]
        self.lamp = self.scene.add(
            "lamp",
            make_body(
                c,
                Part("box", LAMP_FOOT_HALF, rgba(LAMP_COLOR)),
                (*lamp_xy, TABLE_HEIGHT + LAMP_FOOT_HALF[2]),
                yaw,
                links=lamp_links,
            ),
        )

        self.bulbs = {}
        for color, xy in zip((first_color, distractor_color), holder_xys):
            holder = make_body(
                c,
                Part("box", HOLDER_HALF, rgba(color)),
                (*xy, TABLE_HEIGHT + HOLDER_HALF[2]),
                yaw + float(rng.uniform(-0.4, 0.4)),
                links=socket_ring(HOLDER_HALF[2], color),
            )
            self.scene.add(f"{color}_holder", holder)
            glass = Link(
                Part("sphere", (GLASS_RADIUS,), rgba(GLASS_COLOR)), mass=0.03, origin=(0.0, 0.0, GLASS_CENTER)
            )
            bulb = make_body(
                c,
                Part("cylinder", (SCREW_RADIUS, SCREW_HEIGHT), rgba(SCREW_COLOR)),
                (*xy, TABLE_HEIGHT + 2 * HOLDER_HALF[2] - BULB_BOTTOM + 0.001),
                float(rng.uniform(-np.pi, np.pi)),
                base_mass=0.03,
                links=[glass],
            )
            self.bulbs[color] = self.scene.add(f"{color}_bulb", bulb, graspable=True)
        self.bulb = self.bulbs[target_color]

        self.lit = {color: False for color in self.bulbs}
        self.scene.step_hooks.append(self._update_light)

    # ------------------------------------------------------------------ success
    def seated(self, bulb: int) -> bool:
        position, quaternion = base_pose(self.client, bulb)
        off_axis = np.linalg.norm(position[:2] - self.lamp_xy)
        height = position[2] + BULB_BOTTOM - LAMP_FLOOR
        tilt = np.arccos(np.clip(Rotation.from_quat(quaternion).as_matrix()[2, 2], -1.0, 1.0))
        return bool(
            off_axis < AXIS_TOLERANCE
            and HEIGHT_TOLERANCE[0] < height < HEIGHT_TOLERANCE[1]
            and tilt < TILT_TOLERANCE
        )

    def success(self) -> bool:
        return self.seated(self.bulb) and self.nothing_grasped()

    def _update_light(self) -> None:
        """Scene step hook: a seated bulb's glass glows; it goes dark again when taken out."""
        for color, bulb in self.bulbs.items():
            seated = self.seated(bulb)
            if seated != self.lit[color]:
                self.lit[color] = seated
                self.scene.set_color(f"{color}_bulb", 0, LIT_COLOR if seated else GLASS_COLOR)

    # ------------------------------------------------------------------ expert
    def expert(self):
        bulb_pos, _ = base_pose(self.client, self.bulb)
        grasp_yaw = self.gripper_yaw() + GRASP_YAW
        yield from self.pick(bulb_pos + np.array([0.0, 0.0, GLASS_CENTER]), grasp_yaw, lift=0.15)

        seat = np.array([*self.lamp_xy, LAMP_FLOOR - BULB_BOTTOM + PLACE_CLEARANCE])
        yield from self.place_and_twist(self.bulb, seat, grasp_yaw, TWIST, release_apart=True)
