"""How the arm reaches a keyframe's pose, as RLBench's: the straight Cartesian path (linear in
position, slerp in rotation) solved by IK every centimetre and checked for collisions, else a way
up, across and down, else a joint path planned around the obstacles (sim/planning.py)."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager

import numpy as np
import pybullet as p
from scipy.spatial.transform import Rotation, Slerp

from sim.actions import Action
from sim.geometry import SCENE_BOUNDS, angle_between
from sim.planning import plan_joint_path
from sim.robot import HOME, IK_POSITION_TOL, IK_ROTATION_TOL, TCP_LINK

PATH_STEP = 0.01  # metres between IK solutions along a path
COLLISION_DEPTH = 0.004  # penetration (m) that counts as a collision when checking a path
OVER_LIFT = 0.1  # metres above the higher end of a blocked straight path, for the way over
GOAL_SEEDS = 6  # random IK seeds tried for a planned motion's goal, after the current joints and home


class Reaching:
    """The Scene's path finding (a mixin: it works on the Scene's client, robot and kinematics)."""

    def _plan_around(
        self, position: np.ndarray, quaternion: np.ndarray, ignore_collisions: bool
    ) -> list[np.ndarray] | None:
        """A path to the pose when the straight one is blocked: first straight up, across and down
        (the way over what stands between), if that is free; else a joint path, an IK goal (seeded
        from the current joints, home, then random configurations) that is free and RRT-Connect
        to it; None when neither is found."""
        if not ignore_collisions:
            over = self._over_the_top(position, quaternion)
            if over is not None:
                return over
        rng = np.random.default_rng([self.seed, len(self.motions)])
        kin = self.kinematics
        lower, upper = np.asarray(kin.lower[:7]), np.asarray(kin.upper[:7])
        start = self.robot.arm_q()
        seeds = [start, np.asarray(HOME)] + [rng.uniform(lower, upper) for _ in range(GOAL_SEEDS)]
        with self._kinematic_check() as collides:
            blocked = (lambda q: False) if ignore_collisions else collides
            for seed in seeds:
                goal, pos_err, rot_err = kin.ik(position, quaternion, seed)
                if pos_err <= IK_POSITION_TOL and rot_err <= IK_ROTATION_TOL and not blocked(goal):
                    break
            else:
                return None  # the pose is out of reach, or only reached in collision
            return plan_joint_path(start, goal, lower, upper, blocked, seed=[self.seed, len(self.motions), 1])

    def _already_at(self, action: Action) -> bool:
        position, quaternion = self.robot.tcp_pose()
        return (
            float(np.linalg.norm(position - np.asarray(action.position))) < 1.5 * IK_POSITION_TOL
            and angle_between(quaternion, action.quaternion) < IK_ROTATION_TOL
        )

    def _plan(
        self,
        position: np.ndarray,
        quaternion: np.ndarray,
        start: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    ) -> list[np.ndarray] | None:
        """The straight Cartesian path by IK, from the arm as it is or from `start` (position,
        quaternion, joints); None where IK loses the path."""
        start_pos, start_quat, q = (
            start if start is not None else (*self.robot.tcp_pose(), self.robot.arm_q())
        )
        distance = float(np.linalg.norm(position - start_pos))
        angle = angle_between(start_quat, quaternion)
        n = max(2, int(np.ceil(max(distance / PATH_STEP, angle / np.radians(4.0)))) + 1)
        slerp = Slerp([0.0, 1.0], Rotation.from_quat([start_quat, quaternion]))
        path = [q]
        for s in np.linspace(0.0, 1.0, n)[1:]:
            target_pos = start_pos + s * (position - start_pos)
            target_quat = slerp([s]).as_quat()[0]
            q_next, pos_err, rot_err = self.kinematics.ik(target_pos, target_quat, q)
            # A big jump between neighbouring solutions is a branch flip, not a path.
            if (
                pos_err > 2 * IK_POSITION_TOL
                or rot_err > 2 * IK_ROTATION_TOL
                or np.max(np.abs(q_next - q)) > 0.6
            ):
                return None
            q = q_next
            path.append(q)
        if pos_err > IK_POSITION_TOL or rot_err > IK_ROTATION_TOL:
            return None
        return path

    def _over_the_top(self, position: np.ndarray, quaternion: np.ndarray) -> list[np.ndarray] | None:
        """Straight up to OVER_LIFT above the higher of the two poses, across, and straight down
        to the target; the joint path when every leg is found and free, else None."""
        start_pos, start_quat = self.robot.tcp_pose()
        height = min(max(start_pos[2], position[2]) + OVER_LIFT, SCENE_BOUNDS[5] - 0.02)
        legs = (
            (np.array([*start_pos[:2], height]), start_quat),
            (np.array([*position[:2], height]), quaternion),
            (position, quaternion),
        )
        path, pose, q = [self.robot.arm_q()], (start_pos, start_quat), self.robot.arm_q()
        for leg_pos, leg_quat in legs:
            leg = self._plan(leg_pos, leg_quat, start=(*pose, q))
            if leg is None or self._path_collides(leg):
                return None
            path.extend(leg[1:])
            pose, q = (leg_pos, leg_quat), leg[-1]
        return path

    def _path_collides(self, path: list[np.ndarray]) -> bool:
        """Check the path kinematically against everything but the robot and what it holds."""
        with self._kinematic_check() as collides:
            return any(collides(q) for q in path[1:])

    @contextmanager
    def _kinematic_check(self) -> Iterator[Callable[[np.ndarray], bool]]:
        """Yields `collides(q)`: whether the arm at joints `q` (and a held body, carried along)
        penetrates another body deeper than COLLISION_DEPTH. Kinematic, on a copy of the state
        saved once for all the configurations checked inside and restored after them."""
        c, robot = self.client, self.robot.id
        saved = p.saveState(physicsClientId=c)
        try:
            others = [
                p.getBodyUniqueId(i, physicsClientId=c) for i in range(p.getNumBodies(physicsClientId=c))
            ]
            held = self.grasp.body if self.grasp else None
            others = [body for body in others if body not in (robot, held)]
            carried = (
                held is not None and self.grasp.link < 0
            )  # a free body moves with the hand, a link does not

            def collides(q: np.ndarray) -> bool:
                for joint, value in enumerate(q):
                    p.resetJointState(robot, joint, value, physicsClientId=c)
                if carried:
                    tcp = p.getLinkState(robot, TCP_LINK, computeForwardKinematics=True, physicsClientId=c)
                    pose = p.multiplyTransforms(
                        tcp[0], tcp[1], *self.grasp.relative
                    )  # as _attach_grasped took it
                    p.resetBasePositionAndOrientation(held, pose[0], pose[1], physicsClientId=c)
                p.performCollisionDetection(physicsClientId=c)
                for body in others:
                    for point in p.getClosestPoints(robot, body, 0.0, physicsClientId=c):
                        if point[3] > 0 and point[8] < -COLLISION_DEPTH:  # links of the arm, not its base
                            return True
                    if carried:
                        for point in p.getClosestPoints(held, body, 0.0, physicsClientId=c):
                            if point[8] < -COLLISION_DEPTH:
                                return True
                return False

            yield collides
        finally:
            p.restoreState(saved, physicsClientId=c)
            p.removeState(saved, physicsClientId=c)
