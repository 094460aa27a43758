"""The voxelizer: points scatter-averaged per voxel, samples kept apart, a reused buffer."""

import pytest
import torch

from model.voxel import Voxelizer

BOUNDS = (-0.3, -0.5, 0.6, 0.7, 0.5, 1.6)


def test_voxelizer_averages_points_per_voxel_and_drops_outside():
    vox = Voxelizer(BOUNDS, 10)  # 10 cm voxels
    points = torch.tensor([[[0.01, 0.01, 0.61], [0.03, 0.05, 0.63], [0.55, -0.45, 1.55], [5.0, 0.0, 1.0]]])
    colors = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 1.0]]])
    grid = vox(points, colors)
    assert grid.shape == (1, 10, 10, 10, 10)
    assert grid[0, 9].sum() == 2  # two occupied voxels; the far point is dropped
    ix, iy, iz = 3, 5, 0  # (0.01 + 0.3) / 0.1, (0.01 + 0.5) / 0.1, (0.61 - 0.6) / 0.1
    assert torch.allclose(grid[0, :3, ix, iy, iz], torch.tensor([0.02, 0.03, 0.62]))
    assert torch.allclose(grid[0, 3:6, ix, iy, iz], torch.tensor([0.0, -1.0, -1.0]))  # mean rgb in [-1, 1]
    assert torch.allclose(grid[0, 6:9, ix, iy, iz], torch.tensor([0.3, 0.5, 0.0]))  # index / size
    assert grid[0, :6, 0, 0, 0].abs().sum() == 0  # empty voxels hold zeros


def test_voxelizer_keeps_samples_apart():
    vox = Voxelizer(BOUNDS, 8)
    points = torch.rand(2, 500, 3) * torch.tensor([1.0, 1.0, 1.0]) + torch.tensor([-0.3, -0.5, 0.6])
    colors = torch.rand(2, 500, 3)
    both = vox(points, colors)
    assert torch.allclose(both[1], vox(points[1:], colors[1:])[0])


def test_voxelizing_into_a_reused_buffer_gives_the_same_grid():
    vox = Voxelizer(BOUNDS, 12)
    buffer = torch.full((1, 10, 12, 12, 12), 7.0)  # stale contents must not survive
    for seed in (0, 1):
        g = torch.Generator().manual_seed(seed)
        points = torch.rand(1, 300, 3, generator=g) + torch.tensor([-0.3, -0.5, 0.6])
        colors = torch.rand(1, 300, 3, generator=g)
        assert torch.equal(vox(points, colors, out=buffer), vox(points, colors))
    with pytest.raises(ValueError, match="out must be"):
        vox(points, colors, out=torch.empty(1, 10, 5, 5, 5))
