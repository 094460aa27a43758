"""The Franka Panda: joint-level control in the scene, and IK/FK on a kinematic twin.

The twin is the same URDF in a second PyBullet client with nothing else in it, so IK can be
iterated (reset joints, solve, check by forward kinematics) without disturbing the physics.
"""

from __future__ import annotations

import numpy as np
import pybullet as p
import pybullet_data

from sim.geometry import angle_between

PANDA_URDF = "franka_panda/panda.urdf"
ARM_JOINTS = tuple(range(7))
FINGER_JOINTS = (9, 10)
TCP_LINK = 11  # panda_grasptarget: between the fingertips
HAND_LINK = 8
# The "ready" pose: gripper pointing down above the table, fingers across the x axis.
HOME = (0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785)
FINGER_OPEN, FINGER_CLOSED = 0.04, 0.0
ARM_FORCES = (200.0,) * 4 + (60.0,) * 3
FINGER_FORCE = 40.0

IK_POSITION_TOL = 0.004  # metres
IK_ROTATION_TOL = np.radians(3.0)


def load_panda(client: int, base_position) -> int:
    p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=client)
    robot = p.loadURDF(
        PANDA_URDF,
        list(base_position),
        useFixedBase=True,
        flags=p.URDF_USE_INERTIA_FROM_FILE,
        physicsClientId=client,
    )
    return robot


class PandaKinematics:
    """IK and FK for a Panda at `base_position`, in a private PyBullet client."""

    def __init__(self, base_position):
        self.client = p.connect(p.DIRECT)
        self.robot = load_panda(self.client, base_position)
        info = [
            p.getJointInfo(self.robot, j, physicsClientId=self.client)
            for j in range(p.getNumJoints(self.robot, physicsClientId=self.client))
        ]
        movable = [i for i in info if i[2] != p.JOINT_FIXED]
        self.lower = [float(i[8]) for i in movable]
        self.upper = [float(i[9]) for i in movable]
        self.ranges = [u - lo for lo, u in zip(self.lower, self.upper)]
        self.rest = list(HOME) + [FINGER_OPEN, FINGER_OPEN]

    def close(self) -> None:
        if p.isConnected(self.client):
            p.disconnect(self.client)

    def _set(self, q) -> None:
        for joint, value in zip(ARM_JOINTS, q):
            p.resetJointState(self.robot, joint, float(value), physicsClientId=self.client)

    def fk(self, q) -> tuple[np.ndarray, np.ndarray]:
        self._set(q)
        state = p.getLinkState(
            self.robot, TCP_LINK, computeForwardKinematics=True, physicsClientId=self.client
        )
        return np.asarray(state[4]), np.asarray(state[5])

    def ik(self, position, quaternion, seed) -> tuple[np.ndarray, float, float]:
        """Joint angles reaching the pose from `seed`, with the remaining position and angle error."""
        q = np.asarray(seed, dtype=float)
        best = (q, np.inf, np.inf)
        null_space = dict(
            lowerLimits=self.lower, upperLimits=self.upper, jointRanges=self.ranges, restPoses=self.rest
        )
        for attempt in range(8):
            self._set(q)
            # The null-space pull toward the rest pose keeps the arm tidy but costs millimetres;
            # later rounds refine from the current solution without it.
            solution = p.calculateInverseKinematics(
                self.robot,
                TCP_LINK,
                list(position),
                list(quaternion),
                maxNumIterations=100,
                residualThreshold=1e-6,
                physicsClientId=self.client,
                **(null_space if attempt < 3 else {}),
            )
            q = np.clip(np.asarray(solution[:7]), self.lower[:7], self.upper[:7])
            reached_pos, reached_quat = self.fk(q)
            pos_err = float(np.linalg.norm(reached_pos - np.asarray(position)))
            rot_err = angle_between(reached_quat, quaternion)
            if pos_err + rot_err * 0.1 < best[1] + best[2] * 0.1:
                best = (q, pos_err, rot_err)
            if pos_err < IK_POSITION_TOL / 4 and rot_err < IK_ROTATION_TOL / 4:
                break
        return best


class Panda:
    """The arm in the physics scene: read its state, command joint targets and the fingers."""

    def __init__(self, client: int, base_position):
        self.client = client
        self.base_position = tuple(base_position)
        self.id = load_panda(client, base_position)
        for joint in FINGER_JOINTS:
            p.changeDynamics(
                self.id, joint, lateralFriction=2.0, spinningFriction=0.01, physicsClientId=client
            )
        self.reset()

    def reset(self, q=HOME) -> None:
        for joint, value in zip(ARM_JOINTS, q):
            p.resetJointState(self.id, joint, value, physicsClientId=self.client)
        for joint in FINGER_JOINTS:
            p.resetJointState(self.id, joint, FINGER_OPEN, physicsClientId=self.client)
        self.command_arm(q)
        self.command_fingers(FINGER_OPEN)

    def arm_q(self) -> np.ndarray:
        return np.array([s[0] for s in p.getJointStates(self.id, ARM_JOINTS, physicsClientId=self.client)])

    def arm_qd(self) -> np.ndarray:
        return np.array([s[1] for s in p.getJointStates(self.id, ARM_JOINTS, physicsClientId=self.client)])

    def finger_q(self) -> np.ndarray:
        return np.array([s[0] for s in p.getJointStates(self.id, FINGER_JOINTS, physicsClientId=self.client)])

    def tcp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        state = p.getLinkState(self.id, TCP_LINK, computeForwardKinematics=True, physicsClientId=self.client)
        return np.asarray(state[4]), np.asarray(state[5])

    def command_arm(self, q, qd=None) -> None:
        p.setJointMotorControlArray(
            self.id,
            ARM_JOINTS,
            p.POSITION_CONTROL,
            targetPositions=list(q),
            targetVelocities=list(qd) if qd is not None else [0.0] * 7,
            forces=ARM_FORCES,
            positionGains=[0.3] * 7,
            velocityGains=[1.0] * 7,
            physicsClientId=self.client,
        )

    def command_fingers(self, width_per_finger: float, force: float = FINGER_FORCE) -> None:
        # Both fingers get the same target: they stay symmetric about the TCP.
        p.setJointMotorControlArray(
            self.id,
            FINGER_JOINTS,
            p.POSITION_CONTROL,
            targetPositions=[width_per_finger] * 2,
            forces=[force] * 2,
            positionGains=[0.2] * 2,
            physicsClientId=self.client,
        )
