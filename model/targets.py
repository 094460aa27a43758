"""Between keyframe actions and the policy's discrete heads, and PerAct's SE(3) augmentation.

Rotation is three Euler angles (scipy's extrinsic "xyz"), each in bins of 360 / rotation_bins
degrees centred on multiples of the bin width, as PerAct discretises them.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from model.voxel import Voxelizer


def quaternion_to_bins(quaternion, bins: int) -> np.ndarray:
    """(4,) x, y, z, w -> (3,) Euler bin indices."""
    resolution = 360 / bins
    euler = Rotation.from_quat(quaternion).as_euler("xyz", degrees=True) + 180.0
    return np.round(euler / resolution).astype(int) % bins


def bins_to_quaternion(indices, bins: int) -> np.ndarray:
    resolution = 360 / bins
    euler = np.asarray(indices, dtype=float) * resolution - 180.0
    return Rotation.from_euler("xyz", euler, degrees=True).as_quat()


def grid_cells(positions: torch.Tensor, low: torch.Tensor, cell: torch.Tensor, size: int) -> torch.Tensor:
    """(B, 3) world positions -> (B, 3) integer cells of a size^3 grid whose cells are `cell` (B, 3)
    or (3,) metres from its `low` corner (B, 3) or (3,), clamped into the grid."""
    return torch.floor((positions - low) / cell).long().clamp(0, size - 1)


def flat_index(cells: torch.Tensor, size: int) -> torch.Tensor:
    """(..., 3) integer cells -> (...) flat indices x * D^2 + y * D + z (the (B, D, D, D) layout)."""
    return (cells[..., 0] * size + cells[..., 1]) * size + cells[..., 2]


def flat_to_grid(flat: torch.Tensor, size: int) -> torch.Tensor:
    """(B,) flat indices -> (B, 3) integer cells (x, y, z) of a size^3 grid."""
    return torch.stack([flat // (size * size), (flat // size) % size, flat % size], dim=-1)


def cell_centres(cells: torch.Tensor, low: torch.Tensor, cell: torch.Tensor) -> torch.Tensor:
    """World positions of the centres of integer cells (..., 3) of a grid from `low` in steps of `cell`."""
    return low + (cells.float() + 0.5) * cell


def translation_index(voxelizer: Voxelizer, position: torch.Tensor) -> torch.Tensor:
    """(B, 3) world positions -> (B,) flat voxel indices of the voxelizer's grid, clamped into it."""
    return flat_index(
        grid_cells(position, voxelizer.bounds[:3], voxelizer.cell, voxelizer.size), voxelizer.size
    )


def index_to_position(voxelizer: Voxelizer, flat: torch.Tensor) -> torch.Tensor:
    """(B,) flat voxel indices -> (B, 3) voxel-centre world positions."""
    return voxelizer.voxel_centers(flat_to_grid(flat, voxelizer.size))


def local_mean_position(
    logits: torch.Tensor, flat: torch.Tensor, low: torch.Tensor, cell: torch.Tensor, radius: int = 1
) -> torch.Tensor:
    """A sub-cell position from the heatmap alone: the probability-weighted mean of the cell
    centres in the (2 radius + 1)^3 window around each flat index (the softmax renormalised
    over the window's cells inside the grid). logits (B, D, D, D) on a grid from `low` (B, 3) in
    steps of `cell` (B, 3), flat (B,) -> (B, 3) metres."""
    d = logits.shape[-1]
    steps = torch.arange(-radius, radius + 1, device=flat.device)
    window = torch.stack(torch.meshgrid(steps, steps, steps, indexing="ij"), dim=-1).reshape(-1, 3)  # (K, 3)
    cells = flat_to_grid(flat, d)[:, None, :] + window[None]  # (B, K, 3)
    inside = ((cells >= 0) & (cells < d)).all(dim=-1)
    cells = cells.clamp(0, d - 1)
    scores = torch.gather(logits.flatten(1), 1, flat_index(cells, d)).masked_fill(~inside, float("-inf"))
    weights = scores.softmax(dim=-1)  # (B, K)
    return torch.einsum("bk,bkc->bc", weights, cell_centres(cells, low[:, None], cell[:, None]))


def grid_probabilities(logits: torch.Tensor) -> torch.Tensor:
    """(B, D, D, D) translation logits -> their softmax over the whole grid, same shape."""
    return logits.flatten(1).softmax(-1).reshape(logits.shape)


def half_voxel_shift(voxelizer: Voxelizer) -> torch.Tensor:
    """(3,) metres: the shift of the scene the shift_press readout reads a second heatmap of (model/decoding.py)."""
    return voxelizer.cell / 2


def fine_heatmap(probabilities: torch.Tensor, shifted: torch.Tensor) -> torch.Tensor:
    """The shift_press readout's fine heatmap: (B, D, D, D) probabilities of the scene and of the scene
    shifted by `half_voxel_shift` along +x, +y, +z -> (B, 2D, 2D, 2D) their sum on a grid twice as
    fine (each voxel covers 2^3 fine cells; the shifted grid's voxels straddle the plain grid's,
    so the two together tell which half of a voxel the target lies in). A point p lands in the
    shifted grid's voxel i when p + h is in voxel i, i.e. fine cells 2i - 1 and 2i."""

    def fine(p: torch.Tensor) -> torch.Tensor:
        return p.repeat_interleave(2, 1).repeat_interleave(2, 2).repeat_interleave(2, 3)

    heat = fine(probabilities)
    heat[:, :-1, :-1, :-1] += fine(shifted)[:, 1:, 1:, 1:]  # the shifted grid's last half voxel lies outside
    return heat


HOVER_TOLERANCE_M = 0.01  # how straight above, and how close to a listed height, a hover keyframe lies


UP = np.array([0.0, 0.0, 1.0])


def hover_target(position, following, heights: tuple[float, ...]) -> tuple[np.ndarray, int]:
    """A keyframe's translation target for a model with hover heights (`ModelConfig.hover_heights`).

    A keyframe straight above the `following` one (within 1 cm across) by one of `heights` (within
    1 cm), as the expert's approach above its grasp and its carry above its place, is learned as
    the following keyframe's position and the class 1 + that height's index; any other (or the
    last, `following` None) as its own position and class 0.
    """
    position = np.asarray(position, dtype=float)
    if following is not None and len(heights):
        below = np.asarray(following, dtype=float)
        offset = position - below
        along = float(offset @ UP)
        across = np.linalg.norm(offset - along * UP)
        gaps = np.abs(np.asarray(heights, dtype=float) - along)
        if across < HOVER_TOLERANCE_M and gaps.min() < HOVER_TOLERANCE_M:
            return below, int(gaps.argmin()) + 1
    return position, 0


def hover_height(heights: tuple[float, ...], hover_class: torch.Tensor) -> torch.Tensor:
    """(B,) hover classes -> (B,) the height in metres (0 for class 0)."""
    table = torch.tensor((0.0, *heights), dtype=torch.float32, device=hover_class.device)
    return table[hover_class.long()]


def augment_se3(
    points: torch.Tensor,
    positions: np.ndarray,
    quaternions: np.ndarray,
    bounds,
    rng: np.random.Generator,
    max_translation: float,
    max_yaw_degrees: float,
    yaw_step: float,
    tries: int = 10,
) -> tuple[torch.Tensor, np.ndarray, np.ndarray]:
    """PerAct's augmentation: a random shift and yaw about the bounds' centre, applied to the
    point clouds (B, N, 3) and the target poses (B, 3), (B, 4) alike, so the target stays
    inside the bounds (a sample whose tries all leave them is kept as it is), each its own transform.
    """
    bounds = np.asarray(bounds, dtype=float)
    low, high = bounds[:3], bounds[3:]
    center = (low + high) / 2
    points = points.clone()
    positions, quaternions = positions.copy(), quaternions.copy()
    steps = int(max_yaw_degrees // yaw_step)
    for b in range(points.shape[0]):
        members = [b]
        for _ in range(tries):
            shift = rng.uniform(-1, 1, size=3) * max_translation * (high - low)
            yaw = np.radians(rng.integers(-steps, steps + 1) * yaw_step)
            rotation = Rotation.from_euler("z", yaw)
            moved = rotation.apply(positions[members] - center) + center + shift
            if np.all(moved >= low) and np.all(moved <= high):
                break
        else:
            continue
        matrix = torch.as_tensor(rotation.as_matrix(), dtype=points.dtype)
        offset = torch.as_tensor(center + shift, dtype=points.dtype)
        points[b] = (points[b] - torch.as_tensor(center, dtype=points.dtype)) @ matrix.T + offset
        positions[b] = moved[0]
        quaternions[b] = (rotation * Rotation.from_quat(quaternions[b])).as_quat()
    return points, positions, quaternions
