"""The four RLBench cameras: placement, rendering, and lifting depth to world points.

Camera frames follow the OpenCV convention (x right, y down, z forward);
`extrinsics` is camera-to-world, `intrinsics` the usual pinhole K.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pybullet as p
from scipy.spatial.transform import Rotation

CAMERA_NAMES = ("front", "left_shoulder", "right_shoulder", "wrist")
NEAR, FAR = 0.01, 4.0


@dataclass
class CameraFrame:
    rgb: np.ndarray  # uint8 (H, W, 3)
    depth: np.ndarray  # float32 metres (H, W)
    intrinsics: np.ndarray  # (3, 3)
    extrinsics: np.ndarray  # camera-to-world (4, 4)
    # PyBullet's (H, W) int32 object-and-link mask (`ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX`),
    # only when asked for (demo recording); None otherwise
    segmentation: np.ndarray | None = None


@dataclass(frozen=True)
class CameraSpec:
    eye: tuple[float, float, float]
    target: tuple[float, float, float]
    fov_deg: float = 50.0


# Static cameras in the world frame, placed as RLBench's: one facing the robot across the
# table, two over the robot's shoulders.
STATIC_CAMERAS = {
    "front": CameraSpec(eye=(1.25, 0.0, 1.55), target=(0.15, 0.0, 0.78), fov_deg=45.0),
    "left_shoulder": CameraSpec(eye=(-0.25, 0.55, 1.45), target=(0.3, -0.05, 0.76), fov_deg=55.0),
    "right_shoulder": CameraSpec(eye=(-0.25, -0.55, 1.45), target=(0.3, 0.05, 0.76), fov_deg=55.0),
}
WRIST_FOV_DEG = 70.0
# The wrist camera sits on the hand, behind the fingertips, looking along the fingers.
WRIST_OFFSET = np.array([0.05, 0.0, -0.09])  # in the gripper (TCP) frame


def intrinsics_for(fov_deg: float, width: int, height: int) -> np.ndarray:
    f = 0.5 * height / np.tan(np.radians(fov_deg) / 2)
    return np.array([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]])


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Camera-to-world transform (OpenCV axes) for a camera at `eye` looking at `target`."""
    eye, target, up = (np.asarray(v, dtype=float) for v in (eye, target, up))
    forward = target - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-6:  # looking straight along `up`
        right = np.cross(forward, [1.0, 0.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, down, forward], axis=1)
    pose[:3, 3] = eye
    return pose


def wrist_extrinsics(tcp_position, tcp_quaternion) -> np.ndarray:
    rot = Rotation.from_quat(tcp_quaternion).as_matrix()
    pose = np.eye(4)
    # Gripper z is the approach direction: the camera looks along it; image right = gripper y,
    # image down = -gripper x (a right-handed frame).
    pose[:3, :3] = rot @ np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    pose[:3, 3] = np.asarray(tcp_position) + rot @ WRIST_OFFSET
    return pose


def _view_matrix(extrinsics: np.ndarray) -> list[float]:
    """PyBullet's (OpenGL, column-major) view matrix from an OpenCV camera-to-world pose."""
    world_to_cam = np.linalg.inv(extrinsics)
    opencv_to_opengl = np.diag([1.0, -1.0, -1.0, 1.0])
    return (opencv_to_opengl @ world_to_cam).T.reshape(-1).tolist()


def render(
    client: int,
    extrinsics: np.ndarray,
    intrinsics: np.ndarray,
    width: int,
    height: int,
    renderer: int,
    segmentation: bool = False,
) -> CameraFrame:
    fov = np.degrees(2 * np.arctan(0.5 * height / intrinsics[1, 1]))
    projection = p.computeProjectionMatrixFOV(fov, width / height, NEAR, FAR, physicsClientId=client)
    flags = p.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX if segmentation else p.ER_NO_SEGMENTATION_MASK
    _, _, rgba, zbuffer, mask = p.getCameraImage(
        width,
        height,
        _view_matrix(extrinsics),
        projection,
        renderer=renderer,
        flags=flags,
        physicsClientId=client,
    )
    rgb = np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[..., :3].copy()
    zbuffer = np.asarray(zbuffer, dtype=np.float32).reshape(height, width)
    depth = (FAR * NEAR / (FAR - (FAR - NEAR) * zbuffer)).astype(np.float32)
    seg = np.asarray(mask, dtype=np.int32).reshape(height, width) if segmentation else None
    return CameraFrame(
        rgb=rgb, depth=depth, intrinsics=intrinsics.copy(), extrinsics=extrinsics.copy(), segmentation=seg
    )


def split_segmentation(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(body ids, link indices) of an object-and-link mask; body -1 where no object was hit."""
    hit = mask >= 0
    body = np.where(hit, mask & ((1 << 24) - 1), -1)
    link = np.where(hit, (mask >> 24) - 1, -1)
    return body, link


def depth_to_world(depth: np.ndarray, intrinsics: np.ndarray, extrinsics: np.ndarray) -> np.ndarray:
    """Lift a metric depth image to world points, (H, W, 3)."""
    height, width = depth.shape
    v, u = np.meshgrid(np.arange(height) + 0.5, np.arange(width) + 0.5, indexing="ij")
    x = (u - intrinsics[0, 2]) / intrinsics[0, 0] * depth
    y = (v - intrinsics[1, 2]) / intrinsics[1, 1] * depth
    points_cam = np.stack([x, y, depth], axis=-1)
    return points_cam @ extrinsics[:3, :3].T + extrinsics[:3, 3]
