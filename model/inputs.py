"""Observations as the networks take them: point clouds for the voxelizer, image stacks for
the skill model, proprioception. Training and the acting agent both go through here."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from sim.cameras import CAMERA_NAMES, depth_to_world
from sim.observation import Observation

MAX_DEPTH = 3.0  # metres; farther depth (floor, background) is clipped for the image stacks
MAX_HISTORY = 8  # decision observations the top level sees
PROPRIO_DIM = 4  # gripper open, two finger joints, timestep (PerAct's low-dimensional state): proprio_vector
CAMERAS = len(CAMERA_NAMES)
CHANNELS_PER_CAMERA = 4  # rgb in [-1, 1] + depth in metres: image_stack
IMAGE_CHANNELS = CAMERAS * CHANNELS_PER_CAMERA


def camera_arrays(observation: Observation) -> dict[str, np.ndarray]:
    """The same layout `DemoDataset.cameras` gives: rgb (4, H, W, 3), depth, intrinsics, extrinsics."""
    frames = [observation.cameras[name] for name in CAMERA_NAMES]
    return {
        "rgb": np.stack([f.rgb for f in frames]),
        "depth": np.stack([f.depth for f in frames]),
        "intrinsics": np.stack([f.intrinsics for f in frames]),
        "extrinsics": np.stack([f.extrinsics for f in frames]),
    }


def point_cloud(cameras: dict[str, np.ndarray]) -> tuple[torch.Tensor, torch.Tensor]:
    """World points (N, 3) and colours in [0, 1] (N, 3) of all four cameras."""
    points = np.concatenate(
        [
            depth_to_world(depth, intrinsics, extrinsics).reshape(-1, 3)
            for depth, intrinsics, extrinsics in zip(
                cameras["depth"], cameras["intrinsics"], cameras["extrinsics"]
            )
        ]
    )
    colors = cameras["rgb"].reshape(-1, 3).astype(np.float32) / 255.0
    return torch.from_numpy(points.astype(np.float32)), torch.from_numpy(colors)


def image_stack(cameras: dict[str, np.ndarray]) -> torch.Tensor:
    """(16, H, W): for each camera RGB in [-1, 1] then depth in metres (clipped), channel-stacked."""
    rgb = torch.from_numpy(cameras["rgb"]).float().permute(0, 3, 1, 2) / 127.5 - 1.0  # (4, 3, H, W)
    depth = torch.from_numpy(cameras["depth"]).float().clamp(0.0, MAX_DEPTH)[:, None]  # (4, 1, H, W)
    return torch.cat([rgb, depth], dim=1).reshape(-1, *rgb.shape[2:])


FINGER_OPEN_M = 0.04  # a Panda finger joint fully open: proprio_vector's scale
# Both fingers' openings summed, metres, below which a closed gripper holds nothing: closed on
# nothing they read 0 mm; on the thinnest thing the experts grasp (the drawer handle) 16 mm.
EMPTY_GRIP_M = 0.005


def proprio_vector(gripper_open: float, finger_positions, timestep: int, max_timestep: int) -> torch.Tensor:
    """(4,): gripper open, the two finger joints scaled to 0..1, the keyframe timestep in [-1, 1]."""
    t = min(timestep, max_timestep - 1) / max(1, max_timestep - 1) * 2.0 - 1.0
    fingers = np.asarray(finger_positions, dtype=np.float32) / FINGER_OPEN_M
    return torch.tensor([float(gripper_open), fingers[0], fingers[1], t], dtype=torch.float32)


def closed_on_nothing(proprio: torch.Tensor) -> torch.Tensor:
    """(B, 4) proprio vectors -> (B,) bool: the gripper closed with nothing between its fingers
    (pressing or pushing with them; the shift_press readout's steps)."""
    return (proprio[:, 0] < 0.5) & (proprio[:, 1:3].sum(-1) * FINGER_OPEN_M < EMPTY_GRIP_M)


def resize_stacks(images: torch.Tensor, image_size: int) -> torch.Tensor:
    """(N, 16, H, W) image stacks -> (N, 16, image_size, image_size), area-averaged (the skill CNN's input)."""
    if images.shape[-1] == image_size:
        return images
    return F.interpolate(images, size=(image_size, image_size), mode="area")


def history_tensors(
    stacks: list[torch.Tensor], proprios: list[torch.Tensor], timesteps: list[int], image_size: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    return (
        resize_stacks(torch.stack(stacks), image_size),
        torch.stack(proprios),
        torch.tensor(timesteps, dtype=torch.long),
    )


def pad(tensors: list[torch.Tensor], length: int) -> torch.Tensor:
    return torch.stack([F.pad(t, [0, 0] * (t.ndim - 1) + [0, length - len(t)]) for t in tensors])
