"""Keypoints in a voxel grid, and each voxel's offset from them.

`RelativeFeatures`: every voxel gets its offset from each keypoint and its distance to it, passed
through a per-voxel MLP and added to its features. Why: a target set by two objects ("behind the
red block, away from the blue target") is a function of two offsets, which a per-voxel MLP
computes directly, where convolutions must approximate the product of two positions across the
grid (relation networks, Santoro et al.; Transporter's keypoints, Kulkarni et al.).

The keypoints are the named words' points (model/named.py). Learned keypoints, queries of the
words each picking out voxels by a softmax and trained only through the action loss, went to the
answer rather than the objects (docs/lab/grounding.md rows 31 and 34; tag lab/unet-keypoints).

Keypoints are in the voxels' index units: 0 to 1 across the grid.
"""

from __future__ import annotations

import torch
from einops import rearrange
from torch import nn

from model.layers import act
from model.policy import CONV_FORMAT
from model.voxel import INDEX

EMPTY = -1e4  # an empty voxel's logit: never a keypoint's, yet no NaN when a grid is empty
SCALE = 4.0  # offsets across the grid span about [-1, 1] x SCALE / 4: units near one for the MLP


def mean_position(weights: torch.Tensor, voxels: torch.Tensor) -> torch.Tensor:
    """weights (B, K, D, D, D or V) over the grid -> each weighting's position (B, K, 3): the sum of
    the voxels' index channels under it (a mean when the weights sum to one)."""
    return torch.einsum("bkv,bcv->bkc", weights.flatten(2), voxels[:, INDEX].flatten(2))


class RelativeFeatures(nn.Module):
    """forward(features (B, F, D, D, D), voxels (B, 10.., D, D, D), keypoints (B, K, 3), present
    (B, K) | None: which keypoints are there, 1 or 0) -> features + what each voxel reads from its
    offsets (B, F, D, D, D)."""

    def __init__(self, feat: int, keypoints: int):
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Conv3d(5 * keypoints, feat, kernel_size=1), act(), nn.Conv3d(feat, feat, kernel_size=1)
        )

    def forward(
        self,
        features: torch.Tensor,
        voxels: torch.Tensor,
        keypoints: torch.Tensor,
        present: torch.Tensor | None = None,
    ) -> torch.Tensor:
        batch = features.shape[0]
        if present is None:
            present = keypoints.new_ones(keypoints.shape[:2])
        position = voxels[:, INDEX].flatten(2)  # (B, 3, V)
        offsets = (position[:, None] - keypoints[..., None]) * SCALE  # (B, K, 3, V)
        distances = offsets.norm(dim=2, keepdim=True)  # (B, K, 1, V)
        there = present[..., None, None].expand_as(distances)
        relative = torch.cat([offsets, distances], dim=2) * there
        relative = rearrange(torch.cat([relative, there], dim=2), "b k c v -> b (k c) v")
        relative = relative.view(batch, -1, *features.shape[2:]).contiguous(memory_format=CONV_FORMAT)
        return features + self.mlp(relative)
