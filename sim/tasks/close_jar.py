"""close_jar: pick the lid up from the table, put it on the jar of the named colour, screw it on.

Two jars of different colours stand on the table (static: glued down, so a bump cannot topple
them) with a flat lid beside them. The lid is a disc with a knob on top; the expert grasps the
knob top-down, carries the lid over the target jar, lowers it onto the jar's neck, twists it a
quarter turn clockwise (seen from above) while holding it, lets go and backs off. The lid is
wider than the jar's neck, so a few millimetres of placement error still leave it resting flat
on top.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from sim.geometry import TABLE_HEIGHT
from sim.objects import COLOR_NAMES, COLORS, Link, Part, base_pose, make_body, rgba
from sim.tasks.base import Task, sample_layout, two_colors

JAR_RADIUS, JAR_HEIGHT = 0.03, 0.075  # the coloured body
NECK_RADIUS, NECK_HEIGHT = 0.026, 0.008  # a grey thread ring on top, what the lid rests on
JAR_TOP = TABLE_HEIGHT + JAR_HEIGHT + NECK_HEIGHT
LID_RADIUS, LID_THICKNESS = 0.036, 0.01  # wider than the neck: forgiving to place
KNOB_RADIUS, KNOB_HEIGHT = 0.014, 0.025  # fits between the open fingers
LID_COLOR = (0.78, 0.62, 0.28)  # brass
KNOB_COLOR = (0.2, 0.2, 0.22)
GRASP_BELOW_KNOB_TOP = 0.007  # TCP depth on the knob; the fingertips reach ~11 mm below the TCP

# Success: the lid's axis near the jar's axis, its underside on the neck, lying flat.
AXIS_TOLERANCE = 0.02
HEIGHT_TOLERANCE = (-0.005, 0.012)
TILT_TOLERANCE = 0.3  # radians

# Gripper yaws (relative to home) allowed at the grasp: the -90 degree twist then stays well inside
# joint 7's range and in poses the IK solves accurately. The knob is round, so any of them grasps it.
GRASP_YAWS = np.radians(np.arange(20.0, 111.0, 5.0))
PREFERRED_YAW = np.pi / 4
# The hand's footprint (half extents across and along the fingers' opening direction) around the
# TCP. At the knob's height it is below the jars' tops, so it must not straddle a jar.
HAND_HALF = (0.035, 0.105)
TWIST = -np.pi / 2  # clockwise seen from above
PLACE_CLEARANCE = 0.002  # the lid is twisted just above the neck, then dropped


class CloseJar(Task):
    name = "close_jar"
    variation_names = COLOR_NAMES
    colors = COLORS  # the two jars
    partners_by_name = True
    templates = (
        "close the %s jar",
        "screw on the %s jar lid",
        "grasping the lid, lift it from the table and use it to seal the %s jar",
        "pick up the lid from the table and put it on the %s jar",
    )
    paraphrases = (
        "cap the %s jar",
        "seal the %s jar with the lid",
        "could you close the %s jar with its lid",
    )

    def build(self) -> None:
        c, rng = self.client, self.rng
        (first_color, distractor_color), target_color = two_colors(self)

        # RLBench rotates the whole layout within +-0.6 pi.
        yaw, spots = sample_layout(rng, (0.055,) * 3, ((-0.1, -0.13), (0.1, 0.13)), 0.6 * np.pi)

        self.jars = {}
        for color, xy in zip((first_color, distractor_color), spots):
            neck = Link(
                Part("cylinder", (NECK_RADIUS, NECK_HEIGHT), rgba((0.55, 0.55, 0.58))),
                origin=(0.0, 0.0, JAR_HEIGHT / 2 + NECK_HEIGHT / 2),
            )
            body = make_body(
                c,
                Part("cylinder", (JAR_RADIUS, JAR_HEIGHT), rgba(color)),
                (*xy, TABLE_HEIGHT + JAR_HEIGHT / 2),
                yaw,
                links=[neck],
            )
            self.jars[color] = self.scene.add(f"{color}_jar", body)
        self.target_jar = self.jars[target_color]

        knob = Link(
            Part("cylinder", (KNOB_RADIUS, KNOB_HEIGHT), rgba(KNOB_COLOR)),
            mass=0.02,
            origin=(0.0, 0.0, LID_THICKNESS / 2 + KNOB_HEIGHT / 2),
        )
        self.lid = self.scene.add(
            "lid",
            make_body(
                c,
                Part("cylinder", (LID_RADIUS, LID_THICKNESS), rgba(LID_COLOR)),
                (*spots[2], TABLE_HEIGHT + LID_THICKNESS / 2 + 0.001),
                float(rng.uniform(-np.pi, np.pi)),
                base_mass=0.05,
                links=[knob],
            ),
            graspable=True,
        )

    # ------------------------------------------------------------------ success
    def lid_on(self, jar: int) -> bool:
        lid_pos, lid_quat = base_pose(self.client, self.lid)
        jar_pos, _ = base_pose(self.client, jar)
        off_axis = np.linalg.norm(lid_pos[:2] - jar_pos[:2])
        height = lid_pos[2] - LID_THICKNESS / 2 - JAR_TOP  # the lid's underside above the neck
        tilt = np.arccos(np.clip(Rotation.from_quat(lid_quat).as_matrix()[2, 2], -1.0, 1.0))
        return bool(
            off_axis < AXIS_TOLERANCE
            and HEIGHT_TOLERANCE[0] < height < HEIGHT_TOLERANCE[1]
            and tilt < TILT_TOLERANCE
        )

    def success(self) -> bool:
        return self.lid_on(self.target_jar) and self.nothing_grasped()

    # ------------------------------------------------------------------ expert
    def _grasp_yaw(self, lid_xy) -> float:
        """The allowed yaw whose hand footprint keeps farthest from the jars (ties: nearest PREFERRED_YAW)."""
        jar_offsets = [base_pose(self.client, jar)[0][:2] - lid_xy for jar in self.jars.values()]

        def clearance(yaw: float) -> float:
            across = np.array([np.cos(yaw), np.sin(yaw)])  # the TCP x axis; the fingers open along y
            along = np.array([-np.sin(yaw), np.cos(yaw)])
            gaps = []
            for offset in jar_offsets:
                outside = np.maximum(np.abs([offset @ across, offset @ along]) - HAND_HALF, 0.0)
                gaps.append(np.linalg.norm(outside) - JAR_RADIUS)
            return min(gaps)

        home = self.gripper_yaw()
        scores = [min(clearance(home + y), 0.03) - 0.001 * abs(y - PREFERRED_YAW) for y in GRASP_YAWS]
        return float(home + GRASP_YAWS[int(np.argmax(scores))])

    def expert(self):
        lid_pos, _ = base_pose(self.client, self.lid)
        knob_top = lid_pos[2] + LID_THICKNESS / 2 + KNOB_HEIGHT
        grasp_yaw = self._grasp_yaw(lid_pos[:2])
        yield from self.pick((lid_pos[0], lid_pos[1], knob_top - GRASP_BELOW_KNOB_TOP), grasp_yaw, lift=0.15)

        jar_pos, _ = base_pose(self.client, self.target_jar)
        seat = np.array([jar_pos[0], jar_pos[1], JAR_TOP + LID_THICKNESS / 2 + PLACE_CLEARANCE])
        yield from self.place_and_twist(self.lid, seat, grasp_yaw, TWIST)
