"""Poses, quaternions and the workspace: the small amount of geometry every part shares.

Quaternions are (x, y, z, w), as PyBullet and scipy use them. All rotation maths goes
through `scipy.spatial.transform.Rotation`.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

# PerAct's scene bounds (x0, y0, z0, x1, y1, z1) in world metres: a 1 m cube above the table.
SCENE_BOUNDS = (-0.3, -0.5, 0.6, 0.7, 0.5, 1.6)
TABLE_HEIGHT = 0.75  # the table top, in world z


def in_bounds(position, bounds=SCENE_BOUNDS) -> bool:
    x, y, z = position
    return bounds[0] <= x <= bounds[3] and bounds[1] <= y <= bounds[4] and bounds[2] <= z <= bounds[5]


def quat_down(yaw: float = 0.0) -> np.ndarray:
    """The gripper pointing straight down, its fingers opening across the `yaw` direction."""
    return (Rotation.from_euler("z", yaw) * Rotation.from_euler("x", np.pi)).as_quat()


def quat_facing(direction_yaw: float, fingers_vertical: bool = True) -> np.ndarray:
    """The gripper pointing horizontally along `direction_yaw`.

    With `fingers_vertical` the fingers open up/down (to grip a horizontal bar).
    """
    z_axis = np.array([np.cos(direction_yaw), np.sin(direction_yaw), 0.0])
    if fingers_vertical:
        y_axis = np.array([0.0, 0.0, -1.0])
    else:
        y_axis = np.array([-np.sin(direction_yaw), np.cos(direction_yaw), 0.0])
    x_axis = np.cross(y_axis, z_axis)
    return Rotation.from_matrix(np.stack([x_axis, y_axis, z_axis], axis=1)).as_quat()


def yaw_of(quaternion) -> float:
    """Rotation about world z of a body's x axis."""
    x_axis = Rotation.from_quat(quaternion).as_matrix()[:, 0]
    return float(np.arctan2(x_axis[1], x_axis[0]))


def rotate_z(vector, yaw: float) -> np.ndarray:
    return Rotation.from_euler("z", yaw).apply(np.asarray(vector, dtype=float))


def quat_yaw(yaw: float) -> np.ndarray:
    return Rotation.from_euler("z", yaw).as_quat()


def angle_between(q1, q2) -> float:
    """The rotation angle (radians) that takes q1 to q2."""
    return float((Rotation.from_quat(q1).inv() * Rotation.from_quat(q2)).magnitude())


def closest_grasp_yaw(yaw: float, reference_yaw: float, symmetry: float = np.pi / 2) -> float:
    """The yaw equivalent to `yaw` under the object's `symmetry` that is nearest `reference_yaw`.

    A parallel gripper grasps a square block equally well every 90 degrees; picking the
    nearest keeps the wrist far from its joint limits.
    """
    k = np.round((reference_yaw - yaw) / symmetry)
    return float(yaw + k * symmetry)
