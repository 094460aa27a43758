"""The PyBullet scene: table, Panda, task bodies, grasping, motion to a keyframe, cameras.

One `Scene` owns one physics client. Motion to a keyframe works as RLBench's: a straight
Cartesian path (linear in position, slerp in rotation) solved by IK every centimetre, checked
for reachability and (unless collisions are ignored) for collisions before it runs, then
executed with joint position control while physics steps. A closing gripper attaches what it
closes on (a fixed constraint), as RLBench attaches grasped objects. The paths: sim/reaching.py.
"""

from __future__ import annotations

import importlib.util
import os
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pybullet as p

from sim import cameras as cams
from sim.actions import Action, Failure
from sim.geometry import SCENE_BOUNDS, TABLE_HEIGHT, angle_between, in_bounds
from sim.objects import Part, make_body, rgba
from sim.reaching import Reaching
from sim.robot import (
    FINGER_CLOSED,
    FINGER_JOINTS,
    FINGER_OPEN,
    HOME,
    TCP_LINK,
    Panda,
    PandaKinematics,
)

PHYSICS_HZ = 240
RECORD_EVERY = 12  # physics steps per recorded step: 20 Hz, about RLBench's path-step rate
ROBOT_BASE = (-0.3, 0.0, TABLE_HEIGHT)
LINEAR_SPEED = 0.35  # m/s, peak along a path
ANGULAR_SPEED = 1.8  # rad/s
MAX_JOINT_SPEED = 1.6  # rad/s
SETTLE_STEPS = 2 * RECORD_EVERY  # the arm rests this long at each keyframe
# The episode rules a figure was measured under, recorded in every summary. "planned": a blocked
# straight path is planned around, a pose no path reaches is invalid_path. ("straight", of older
# figures: the straight path only, any collision on it ended the episode.)
MOTION_RULES = "planned"


@dataclass
class Grasp:
    body: int
    link: int
    constraint: int
    # the held body's pose in the TCP frame, so a kinematic check can carry it along a path
    relative: tuple = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))


@dataclass(frozen=True)
class Motion:
    """How one action's motion was found (for `experact bench sim` and the demos)."""

    planned: bool  # the straight path was not free, so a joint path was planned
    plan_ms: float  # time spent finding the path (straight or planned)
    found: bool  # a path was found
    path: tuple = ()  # a planned path's joint configurations (none for a straight one)


def _choose_renderer(client: int) -> int:
    """TinyRenderer (CPU) unless a GPU's EGL plugin loads.

    EXPERACT_RENDERER=tiny|egl|auto (default auto: EGL when an NVIDIA device is present).
    Frames from the two renderers differ slightly, so a dataset should use one of them.
    """
    choice = os.environ.get("EXPERACT_RENDERER", "auto")
    if choice not in ("tiny", "egl", "auto"):
        raise ValueError(f"EXPERACT_RENDERER must be tiny, egl or auto, got {choice!r}")
    if choice == "tiny" or (choice == "auto" and not os.path.exists("/dev/nvidia0")):
        return p.ER_TINY_RENDERER
    egl = importlib.util.find_spec("eglRenderer")
    plugin = p.loadPlugin(egl.origin, "_eglRendererPlugin", physicsClientId=client) if egl else -1
    if plugin < 0:
        if choice == "egl":
            raise RuntimeError("EXPERACT_RENDERER=egl but PyBullet's EGL plugin did not load")
        return p.ER_TINY_RENDERER
    return p.ER_BULLET_HARDWARE_OPENGL


class Scene(Reaching):
    def __init__(self, image_size: int = 128):
        self.image_size = image_size
        self.client = p.connect(p.DIRECT)
        self.renderer = _choose_renderer(self.client)
        self.kinematics = PandaKinematics(ROBOT_BASE)
        self.robot: Panda | None = None
        self._clear_episode()

    # ----------------------------------------------------------------- lifecycle
    def reset(self, seed: int = 0) -> None:
        """An empty table and the robot at home; tasks add their bodies after this. `seed` (the
        episode's) seeds the motion planner, one generator per action, so plans repeat."""
        c = self.client
        p.resetSimulation(physicsClientId=c)
        p.setGravity(0, 0, -9.81, physicsClientId=c)
        p.setTimeStep(1.0 / PHYSICS_HZ, physicsClientId=c)
        p.setPhysicsEngineParameter(
            numSolverIterations=80, deterministicOverlappingPairs=1, physicsClientId=c
        )
        make_body(c, Part("box", (5.0, 5.0, 0.01), (0.35, 0.33, 0.3, 1.0)), (0.0, 0.0, -0.01))  # floor
        make_body(
            c, Part("box", (0.75, 0.8, 0.025), (0.72, 0.58, 0.42, 1.0)), (0.15, 0.0, TABLE_HEIGHT - 0.025)
        )
        self.robot = Panda(c, ROBOT_BASE)
        self._clear_episode()
        self.seed = int(seed)

    def _clear_episode(self) -> None:
        self.bodies: dict[str, int] = {}
        self.graspable: set[int] = set()
        self.colors: dict[str, list[float]] = {}  # "body:link" -> rgba, for colours changed mid-episode
        self.initial_colors: dict[str, list[float]] = {}
        self.grasp: Grasp | None = None
        self.gripper_open = True
        self.physics_steps = 0
        self.step_hooks: list[Callable[[], None]] = []
        self.recorder: Callable[[], None] | None = None
        self.motions: list[Motion] = []  # one per executed action, in order

    def close(self) -> None:
        if p.isConnected(self.client):
            p.disconnect(self.client)
        self.kinematics.close()

    def add(self, name: str, body: int, graspable: bool = False) -> int:
        self.bodies[name] = body
        if graspable:
            self.graspable.add(body)
        return body

    def set_color(self, name: str, link: int, color) -> None:
        """Recolour a body's link (a pressed button, a lit bulb); recorded with every step."""
        rgba_color = list(rgba(color))
        key = f"{name}:{link}"
        if key not in self.initial_colors:
            shapes = p.getVisualShapeData(self.bodies[name], physicsClientId=self.client)
            self.initial_colors[key] = next(list(s[7]) for s in shapes if s[1] == link)
        p.changeVisualShape(self.bodies[name], link, rgbaColor=rgba_color, physicsClientId=self.client)
        self.colors[key] = rgba_color

    def visual_colors(self) -> dict[str, list[list[float]]]:
        """Every task body's colours as drawn now, one rgba per visual shape (build-time paint included)."""
        return {
            name: [list(shape[7]) for shape in p.getVisualShapeData(body, physicsClientId=self.client)]
            for name, body in self.bodies.items()
        }

    def link_colors(self) -> dict[tuple[int, int], list[float]]:
        """(body id, link index) -> rgba of each task body's visual shapes as drawn now (-1: the base)."""
        return {
            (int(shape[0]), int(shape[1])): list(shape[7])
            for body in self.bodies.values()
            for shape in p.getVisualShapeData(body, physicsClientId=self.client)
        }

    # ----------------------------------------------------------------- physics
    def step(self, n: int = 1, record: bool = False) -> None:
        """Advance physics; with `record`, the recorder sees every RECORD_EVERY-th step."""
        for _ in range(n):
            p.stepSimulation(physicsClientId=self.client)
            self.physics_steps += 1
            for hook in self.step_hooks:
                hook()
            if record and self.physics_steps % RECORD_EVERY == 0:
                self.record()

    def record(self) -> None:
        if self.recorder is not None:
            self.recorder()

    def settle(self, seconds: float = 0.5) -> None:
        """Let the world come to rest with the arm holding still."""
        self.robot.command_arm(self.robot.arm_q())
        self.step(int(seconds * PHYSICS_HZ))

    # ----------------------------------------------------------------- motion
    def execute(self, action: Action) -> Failure | None:
        """Move to the action's pose, then open or close the gripper. None means it ran.

        As RLBench: the straight Cartesian path when it is free (or collisions are ignored), else
        a planned joint path (around obstacles unless `ignore_collisions`); a pose no path reaches
        is INVALID_PATH."""
        if not in_bounds(action.position):
            return Failure.OUT_OF_WORKSPACE
        position, quaternion = np.asarray(action.position), np.asarray(action.quaternion)
        began = time.perf_counter()
        path = self._plan(position, quaternion)
        planned = path is None or (not action.ignore_collisions and self._path_collides(path))
        if planned:
            path = self._plan_around(position, quaternion, action.ignore_collisions)
        motion = Motion(
            planned,
            round(1000 * (time.perf_counter() - began), 2),
            path is not None,
            tuple(tuple(float(v) for v in q) for q in path) if planned and path is not None else (),
        )
        self.motions.append(motion)
        if path is None:
            return Failure.INVALID_PATH
        if not self._already_at(action):
            self._follow(path)
        elif action.gripper_open != self.gripper_open:
            # A gripper-only action (same pose) is an action of its own, as RLBench's release
            # waypoint: one recorded step at rest before the gripper acts, so PerAct's heuristic
            # finds the stop before it as a keyframe of its own.
            self.record()
        if action.gripper_open != self.gripper_open:
            self._actuate_gripper(action.gripper_open)
        return None

    def _follow(self, path: list[np.ndarray]) -> None:
        waypoints = np.stack(path)
        joint_travel = np.abs(np.diff(waypoints, axis=0)).sum(axis=0).max() if len(path) > 1 else 0.0
        start_pos, start_quat = self.robot.tcp_pose()
        end_pos, end_quat = self.kinematics.fk(waypoints[-1])
        duration = max(
            float(np.linalg.norm(end_pos - start_pos)) / LINEAR_SPEED * 1.5,
            angle_between(start_quat, end_quat) / ANGULAR_SPEED * 1.5,
            float(joint_travel) / MAX_JOINT_SPEED * 1.5,
            0.25,
        )
        steps = int(np.ceil(duration * PHYSICS_HZ))
        knots = np.linspace(0.0, 1.0, len(path))
        for k in range(1, steps + 1):
            s = 0.5 - 0.5 * np.cos(np.pi * k / steps)  # smooth start and stop
            ds = 0.5 * np.pi / steps * np.sin(np.pi * k / steps) * PHYSICS_HZ
            q = np.array([np.interp(s, knots, waypoints[:, j]) for j in range(7)])
            dq_ds = np.array(
                [np.interp(s, knots[1:], np.diff(waypoints[:, j]) / np.diff(knots)) for j in range(7)]
            )
            self.robot.command_arm(q, dq_ds * ds)
            # The slow last stretch is not recorded: the one step recorded at the rest stands for
            # it, so the heuristic finds one stop there, not a near-stop and then a gripper change.
            self.step(record=k <= steps - RECORD_EVERY)
        # One recorded step for the rest at the end, one for each gripper action: PerAct's
        # keyframe heuristic then finds each stop once, not once per frame spent standing.
        self.robot.command_arm(waypoints[-1])
        self.step(SETTLE_STEPS)
        self.record()

    def _actuate_gripper(self, open_: bool) -> None:
        self.gripper_open = open_
        if open_:
            if self.grasp is not None:
                p.removeConstraint(self.grasp.constraint, physicsClientId=self.client)
                self.grasp = None
            self.robot.command_fingers(FINGER_OPEN)
            self.step(int(0.35 * PHYSICS_HZ))
            self.record()
            return
        self.robot.command_fingers(FINGER_CLOSED)
        self.step(int(0.4 * PHYSICS_HZ))
        self._attach_grasped()
        if self.grasp is not None:
            # Hold the fingers where they stopped, so they do not squeeze through the object.
            self.robot.command_fingers(float(self.robot.finger_q().mean()) - 0.002)
        self.step(int(0.1 * PHYSICS_HZ))
        self.record()

    def _attach_grasped(self) -> None:
        c, robot = self.client, self.robot.id
        touching = [
            {(pt[2], pt[4]) for pt in p.getContactPoints(robot, linkIndexA=finger, physicsClientId=c)}
            for finger in FINGER_JOINTS
        ]
        for body, link in sorted(touching[0] & touching[1]):
            if body in self.graspable:
                tcp = p.getLinkState(robot, TCP_LINK, physicsClientId=c)
                if link < 0:
                    obj_pos, obj_quat = p.getBasePositionAndOrientation(body, physicsClientId=c)
                else:
                    obj_pos, obj_quat = p.getLinkState(body, link, physicsClientId=c)[:2]
                inv_pos, inv_quat = p.invertTransform(tcp[0], tcp[1])
                rel_pos, rel_quat = p.multiplyTransforms(inv_pos, inv_quat, obj_pos, obj_quat)
                constraint = p.createConstraint(
                    robot,
                    TCP_LINK,
                    body,
                    link,
                    p.JOINT_FIXED,
                    [0, 0, 0],
                    parentFramePosition=rel_pos,
                    childFramePosition=[0, 0, 0],
                    parentFrameOrientation=rel_quat,
                    physicsClientId=c,
                )
                p.changeConstraint(constraint, maxForce=400, physicsClientId=c)
                self.grasp = Grasp(body, link, constraint, (tuple(rel_pos), tuple(rel_quat)))
                return

    # ----------------------------------------------------------------- state
    def finger_positions(self) -> np.ndarray:
        return self.robot.finger_q()

    def low_dim_state(self) -> dict:
        """Everything needed to re-render this instant: robot joints, every body's pose and joints."""
        c = self.client
        pos, quat = self.robot.tcp_pose()
        bodies = {}
        for name, body in self.bodies.items():
            base_pos, base_quat = p.getBasePositionAndOrientation(body, physicsClientId=c)
            joints = [
                p.getJointState(body, j, physicsClientId=c)[0]
                for j in range(p.getNumJoints(body, physicsClientId=c))
            ]
            bodies[name] = {"pose": list(base_pos) + list(base_quat), "joints": joints}
        return {
            "joint_positions": self.robot.arm_q().tolist(),
            "joint_velocities": self.robot.arm_qd().tolist(),
            "finger_positions": self.robot.finger_q().tolist(),
            "gripper_pose": pos.tolist() + quat.tolist(),
            "gripper_open": float(self.gripper_open),
            "grasped": self.body_name(self.grasp.body) if self.grasp else None,
            "bodies": bodies,
            "colors": dict(self.colors),
        }

    def body_name(self, body: int) -> str | None:
        """The name a task gave `body` (Scene.add), None for one it did not add (the robot, the table)."""
        return next((name for name, b in self.bodies.items() if b == body), None)

    def restore_visual_state(self, state: dict) -> None:
        """Put robot and bodies where `state` says, for rendering a recorded step (no physics after)."""
        c = self.client
        for joint, value in enumerate(state["joint_positions"]):
            p.resetJointState(self.robot.id, joint, value, physicsClientId=c)
        for joint, value in zip(FINGER_JOINTS, state["finger_positions"]):
            p.resetJointState(self.robot.id, joint, value, physicsClientId=c)
        for name, body_state in state["bodies"].items():
            body = self.bodies[name]
            pose = body_state["pose"]
            p.resetBasePositionAndOrientation(body, pose[:3], pose[3:], physicsClientId=c)
            for joint, value in enumerate(body_state["joints"]):
                p.resetJointState(body, joint, value, physicsClientId=c)
        # Colours changed later in the episode go back to their value at this step.
        for key, original in self.initial_colors.items():
            color = state.get("colors", {}).get(key, original)
            name, link = key.rsplit(":", 1)
            p.changeVisualShape(self.bodies[name], int(link), rgbaColor=color, physicsClientId=c)

    # ----------------------------------------------------------------- cameras
    def camera_poses(self) -> dict[str, np.ndarray]:
        poses = {name: cams.look_at(spec.eye, spec.target) for name, spec in cams.STATIC_CAMERAS.items()}
        poses["wrist"] = cams.wrist_extrinsics(*self.robot.tcp_pose())
        return poses

    def render(self, names=cams.CAMERA_NAMES, segmentation: bool = False) -> dict[str, cams.CameraFrame]:
        size = self.image_size
        poses = self.camera_poses()
        frames = {}
        for name in names:
            fov = cams.WRIST_FOV_DEG if name == "wrist" else cams.STATIC_CAMERAS[name].fov_deg
            frames[name] = cams.render(
                self.client,
                poses[name],
                cams.intrinsics_for(fov, size, size),
                size,
                size,
                self.renderer,
                segmentation,
            )
        return frames


__all__ = ["Scene", "SCENE_BOUNDS", "HOME", "RECORD_EVERY", "PHYSICS_HZ"]
