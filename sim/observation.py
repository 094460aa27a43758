"""The observation contract (docs/architecture.md): four cameras plus proprioception."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sim.cameras import CAMERA_NAMES, CameraFrame


@dataclass
class Observation:
    cameras: dict[str, CameraFrame]
    gripper_pose: np.ndarray  # (7,) x, y, z, qx, qy, qz, qw
    gripper_open: float  # 1.0 open, 0.0 closed (the commanded state, as RLBench)
    finger_positions: np.ndarray  # (2,)
    timestep: int
    extra: dict = field(default_factory=dict)

    def validate(self, image_size: int | None = None) -> None:
        """Raise ValueError naming the first field that breaks the contract."""
        missing = [name for name in CAMERA_NAMES if name not in self.cameras]
        if missing:
            raise ValueError(f"observation lacks cameras: {missing}")
        for name in CAMERA_NAMES:
            frame = self.cameras[name]
            if frame.rgb.ndim != 3 or frame.rgb.shape[2] != 3 or frame.rgb.dtype != np.uint8:
                raise ValueError(
                    f"{name}.rgb must be uint8 (H, W, 3), got {frame.rgb.dtype} {frame.rgb.shape}"
                )
            if frame.depth.shape != frame.rgb.shape[:2]:
                raise ValueError(
                    f"{name}.depth shape {frame.depth.shape} differs from rgb {frame.rgb.shape[:2]}"
                )
            if image_size is not None and frame.rgb.shape[:2] != (image_size, image_size):
                raise ValueError(
                    f"{name} images must be {image_size} x {image_size}, got {frame.rgb.shape[:2]}"
                )
            if not np.all(np.isfinite(frame.depth)):
                raise ValueError(f"{name}.depth has non-finite values")
            if frame.intrinsics.shape != (3, 3) or frame.extrinsics.shape != (4, 4):
                raise ValueError(f"{name} intrinsics must be (3, 3) and extrinsics (4, 4)")
            _check_camera(name, frame)
        pose = np.asarray(self.gripper_pose, dtype=np.float64)
        if pose.shape != (7,):
            raise ValueError("gripper_pose must have 7 values (x, y, z, qx, qy, qz, qw)")
        if not np.all(np.isfinite(pose)):
            raise ValueError("gripper_pose has non-finite values")
        if abs(np.linalg.norm(pose[3:]) - 1.0) > QUATERNION_TOLERANCE:
            raise ValueError(
                f"gripper_pose's quaternion must have norm 1 (within {QUATERNION_TOLERANCE}), "
                f"got {np.linalg.norm(pose[3:]):.4g}"
            )
        fingers = np.asarray(self.finger_positions, dtype=np.float64)
        if fingers.shape != (2,):
            raise ValueError("finger_positions must have 2 values")
        if not np.all(np.isfinite(fingers)):
            raise ValueError("finger_positions has non-finite values")
        if not 0.0 <= float(self.gripper_open) <= 1.0:
            raise ValueError(f"gripper_open must lie in [0, 1], got {self.gripper_open}")


QUATERNION_TOLERANCE = 1e-2  # float32 round trips and hand-typed poses stay well inside it
RIGID_TOLERANCE = 1e-3  # extrinsics: how far R^T R may be from the identity


def _check_camera(name: str, frame: CameraFrame) -> None:
    """What a real camera can give: depth >= 0, a pinhole with positive focal lengths, a rigid
    camera-to-world transform. Anything else would be voxelised into nonsense and logged."""
    if np.any(frame.depth < 0):
        raise ValueError(f"{name}.depth has negative values (depth is metres along the optical axis)")
    intrinsics = np.asarray(frame.intrinsics, dtype=np.float64)
    if not np.all(np.isfinite(intrinsics)):
        raise ValueError(f"{name}.intrinsics has non-finite values")
    if intrinsics[0, 0] <= 0 or intrinsics[1, 1] <= 0 or abs(np.linalg.det(intrinsics)) < 1e-9:
        raise ValueError(
            f"{name}.intrinsics must be an invertible pinhole matrix with positive focal lengths"
        )
    extrinsics = np.asarray(frame.extrinsics, dtype=np.float64)
    if not np.all(np.isfinite(extrinsics)) or np.abs(extrinsics).max() > 1e6:
        raise ValueError(f"{name}.extrinsics has non-finite or absurd values")
    rotation = extrinsics[:3, :3]
    if (
        not np.allclose(extrinsics[3], [0.0, 0.0, 0.0, 1.0], atol=RIGID_TOLERANCE)
        or not np.allclose(rotation.T @ rotation, np.eye(3), atol=RIGID_TOLERANCE)
        or np.linalg.det(rotation) <= 0
    ):
        raise ValueError(
            f"{name}.extrinsics must be a rigid transform (a rotation and a translation, last row 0 0 0 1)"
        )
