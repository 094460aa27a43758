"""The observation contract of DESIGN.md: four cameras plus proprioception."""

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
                raise ValueError(f"{name}.rgb must be uint8 (H, W, 3), got {frame.rgb.dtype} {frame.rgb.shape}")
            if frame.depth.shape != frame.rgb.shape[:2]:
                raise ValueError(f"{name}.depth shape {frame.depth.shape} differs from rgb {frame.rgb.shape[:2]}")
            if image_size is not None and frame.rgb.shape[:2] != (image_size, image_size):
                raise ValueError(f"{name} images must be {image_size} x {image_size}, got {frame.rgb.shape[:2]}")
            if not np.all(np.isfinite(frame.depth)):
                raise ValueError(f"{name}.depth has non-finite values")
            if frame.intrinsics.shape != (3, 3) or frame.extrinsics.shape != (4, 4):
                raise ValueError(f"{name} intrinsics must be (3, 3) and extrinsics (4, 4)")
        if np.asarray(self.gripper_pose).shape != (7,):
            raise ValueError("gripper_pose must have 7 values (x, y, z, qx, qy, qz, qw)")
        if np.asarray(self.finger_positions).shape != (2,):
            raise ValueError("finger_positions must have 2 values")
