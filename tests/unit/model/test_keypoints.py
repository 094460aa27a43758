"""Keypoints (model/keypoints.py): word keypoints land on the occupied voxels, and each voxel reads
its offset from them (and nothing from an absent one)."""

import torch

from model.keypoints import RelativeFeatures, WordKeypoints
from model.voxel import Voxelizer

FEAT, DIM, SIZE = 8, 12, 8


def grid_with(points: torch.Tensor) -> torch.Tensor:
    """The voxel grid of a few points in the unit cube (B, 10, SIZE^3)."""
    return Voxelizer((0.0, 0.0, 0.0, 1.0, 1.0, 1.0), SIZE)(points, torch.rand_like(points))


def make_keypoints(seed: int = 0) -> WordKeypoints:
    torch.manual_seed(seed)
    return WordKeypoints(FEAT, DIM, keypoints=2, heads=2, dim_head=4)


def test_a_keypoint_is_a_mean_of_occupied_voxels_and_follows_the_only_one():
    module = make_keypoints()
    features = torch.randn(1, FEAT, SIZE, SIZE, SIZE)
    context = torch.randn(1, 5, DIM)
    for corner in ((0.1, 0.2, 0.3), (0.7, 0.4, 0.9)):
        voxels = grid_with(torch.tensor([[corner]]))
        index = torch.floor(torch.tensor(corner) * SIZE) / SIZE  # the voxel's index channels
        out, keypoints = module(features, voxels, context, None)
        assert out.shape == features.shape
        assert torch.allclose(keypoints, index.expand(1, 2, 3), atol=1e-5)


def test_the_features_read_each_voxels_offset_and_gradients_reach_the_queries_and_words():
    module = make_keypoints()
    voxels = grid_with(torch.tensor([[[0.1, 0.1, 0.1], [0.9, 0.8, 0.7]]]))
    features = torch.randn(1, FEAT, SIZE, SIZE, SIZE)
    context = torch.randn(1, 5, DIM, requires_grad=True)
    out, keypoints = module(features, voxels, context, None)
    # between the two occupied voxels (index channels 0 and 7/8 along each axis)
    assert ((keypoints >= 0) & (keypoints <= 7 / 8)).all()
    added = (out - features)[0]  # what each voxel reads from its offsets differs from voxel to voxel
    assert added[:, 0, 0, 0].sub(added[:, -1, -1, -1]).abs().sum() > 0
    out.square().sum().backward()
    assert context.grad.abs().sum() > 0 and module.queries.grad.abs().sum() > 0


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
