"""The voxelizer: the cameras' coloured point clouds, scatter-averaged into a grid (PerAct).

Channels per voxel (10): mean xyz (3, world metres), mean RGB scaled to [-1, 1] (3),
voxel index / size (3), occupancy (1). Points outside the bounds are dropped.
"""

from __future__ import annotations

import torch

CHANNELS = 10
COLOR, INDEX, OCCUPANCY = slice(3, 6), slice(6, 9), 9  # where each part of the docstring's channels lies


class Voxelizer:
    def __init__(self, bounds, size: int):
        self.bounds = torch.as_tensor(bounds, dtype=torch.float32)  # (6,) x0 y0 z0 x1 y1 z1
        self.size = int(size)  # voxels per side
        self.cell = (self.bounds[3:] - self.bounds[:3]) / self.size  # (3,) metres: a voxel's edges
        axis = torch.arange(self.size, dtype=torch.float32) / self.size
        grid = torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), dim=0)  # (3, D, D, D)
        self._index_channels = grid  # a constant positional feature, as in PerAct
        self._templates: dict[tuple, torch.Tensor] = {}

    def indices(self, points: torch.Tensor) -> torch.Tensor:
        """Integer voxel coordinates (..., 3) of world points; may lie outside [0, size)."""
        bounds = self.bounds.to(points.device)
        voxel = self.cell.to(points.device)
        return torch.floor((points - bounds[:3]) / voxel).long()

    def voxel_centers(self, index: torch.Tensor) -> torch.Tensor:
        """World position of voxel centres for integer coordinates (..., 3)."""
        bounds = self.bounds.to(index.device)
        return bounds[:3] + (index.float() + 0.5) * self.cell.to(index.device)

    def __call__(
        self, points: torch.Tensor, colors: torch.Tensor, out: torch.Tensor | None = None
    ) -> torch.Tensor:
        """points (B, N, 3) world metres, colors (B, N, 3) in [0, 1] -> grid (B, 10, D, D, D).

        `out`, a grid of that shape, is overwritten and returned: allocating a fresh 100^3 grid
        (40 MB) costs more than voxelizing into one.
        """
        batch = points.shape[0]
        d = self.size
        index = self.indices(points)
        valid = ((index >= 0) & (index < d)).all(dim=-1) & torch.isfinite(points).all(dim=-1)
        cell = (index[..., 0] * d + index[..., 1]) * d + index[..., 2]
        cell = cell + torch.arange(batch, device=points.device)[:, None] * d**3  # one grid per sample
        features = torch.cat([points, colors * 2.0 - 1.0, torch.ones_like(points[..., :1])], dim=-1)
        cell, features = cell[valid], features[valid]
        # Average over the occupied voxels only: most of the grid is empty.
        occupied, inverse = torch.unique(cell, return_inverse=True)
        sums = torch.zeros(len(occupied), 7, device=points.device, dtype=points.dtype)
        sums.index_add_(0, inverse, features)
        values = torch.cat([sums[:, :6] / sums[:, 6:], torch.ones_like(sums[:, 6:])], dim=1)  # (M, 7)
        grid = self._empty_grid(batch, points.device, points.dtype, out)  # (B, 10, D^3)
        sample, position = occupied // d**3, occupied % d**3
        channels = torch.tensor([0, 1, 2, 3, 4, 5, 9], device=points.device)
        grid[sample[:, None], channels[None, :], position[:, None]] = values
        return grid.view(batch, CHANNELS, d, d, d)

    def _empty_grid(self, batch: int, device, dtype, out: torch.Tensor | None) -> torch.Tensor:
        """A grid with only the constant index channels filled in, (B, 10, D^3)."""
        d = self.size
        key = (str(device), dtype)
        if key not in self._templates:
            template = torch.zeros(CHANNELS, d**3, device=device, dtype=dtype)
            template[INDEX] = self._index_channels.to(device, dtype).reshape(3, -1)
            self._templates[key] = template
        template = self._templates[key].expand(batch, -1, -1)
        if out is None:
            return template.clone()
        if tuple(out.shape) != (batch, CHANNELS, d, d, d) or out.dtype != dtype or not out.is_contiguous():
            raise ValueError(f"out must be a contiguous {dtype} tensor of shape {(batch, CHANNELS, d, d, d)}")
        grid = out.view(batch, CHANNELS, -1)
        grid.copy_(template)
        return grid
