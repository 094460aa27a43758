"""Keypoints (model/keypoints.py): each voxel reads its offset from them, and nothing from an absent one."""

import torch

from model.keypoints import RelativeFeatures
from model.voxel import Voxelizer

FEAT, SIZE = 8, 8


def grid_with(points: torch.Tensor) -> torch.Tensor:
    """The voxel grid of a few points in the unit cube (B, 10, SIZE^3)."""
    return Voxelizer((0.0, 0.0, 0.0, 1.0, 1.0, 1.0), SIZE)(points, torch.rand_like(points))


def test_an_absent_keypoint_tells_nothing_wherever_it_lies():
    torch.manual_seed(0)
    module = RelativeFeatures(FEAT, keypoints=2)
    voxels = grid_with(torch.tensor([[[0.1, 0.1, 0.1]]]))
    features = torch.randn(1, FEAT, SIZE, SIZE, SIZE)
    present = torch.tensor([[1.0, 0.0]])
    here = module(features, voxels, torch.tensor([[[0.2, 0.2, 0.2], [0.1, 0.9, 0.5]]]), present)
    there = module(features, voxels, torch.tensor([[[0.2, 0.2, 0.2], [0.7, 0.0, 0.3]]]), present)
    assert torch.equal(here, there)
    moved = module(features, voxels, torch.tensor([[[0.6, 0.2, 0.2], [0.1, 0.9, 0.5]]]), present)
    assert not torch.equal(here, moved)
