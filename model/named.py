"""Named voxels: which voxels of the coarse grid hold a colour the instruction names.

A per-voxel head, conditioned on the words (FiLM), predicts it from the voxel's own channels, and
its probability enters the coarse network as one more input channel. It is taught by the demos'
palette images (sim/demo.py: per pixel, which nameable colour is painted there): a voxel is named
when most of its points are painted a colour whose word the instruction holds. Why: a target set
by two named objects ("behind the red block, away from the blue target") needs both found, and
the keyframe rewards finding the second only through the side it sets (docs/lab/grounding.md
rows 31-32); here every named object is told directly, on every task whose words name colours.

NamedVoxels.forward(voxels (B, 10, D, D, D), condition (B, C)) -> logits (B, D, D, D).
"""

from __future__ import annotations

import re

import numpy as np
import torch
import torch.nn.functional as F
from einops import rearrange
from torch import nn

from model.layers import act, apply_film, film_layer
from model.voxel import CHANNELS, COLOR, OCCUPANCY, Voxelizer


class NamedVoxels(nn.Module):
    def __init__(self, condition_dim: int, feat: int):
        super().__init__()
        self.embed = nn.Sequential(nn.Conv3d(CHANNELS, feat, kernel_size=1), act())
        self.film = film_layer(condition_dim, feat)
        self.out = nn.Sequential(
            nn.Conv3d(feat, feat, kernel_size=1), act(), nn.Conv3d(feat, 1, kernel_size=1)
        )

    def forward(self, voxels: torch.Tensor, condition: torch.Tensor) -> torch.Tensor:
        features = apply_film(self.film, self.embed(voxels), condition)
        return rearrange(self.out(features), "b 1 x y z -> b x y z")


def named_pixels(
    palette: np.ndarray, names: list[str], instruction: str, mapping: dict | None = None
) -> np.ndarray:
    """Per pixel of palette images (..., H, W) (1 + the index in `names` of the colour painted
    there, 0 for none), whether that colour, as shown (`mapping` old name -> new under a colour
    swap), is one the instruction names: (..., H, W) float32 in {0, 1}."""
    shown = [mapping.get(name, name) if mapping else name for name in names]
    said = {name for name in shown if re.search(rf"\b{re.escape(name)}\b", instruction)}
    table = np.array([0.0] + [float(name in said) for name in shown], dtype=np.float32)
    return table[palette.astype(np.int64)]


def named_voxel_targets(points: torch.Tensor, named: torch.Tensor, bounds, size: int) -> torch.Tensor:
    """points (B, N, 3) and their named flags (B, N) -> (B, D, D, D): 1 where most of a voxel's
    points are named, 0 elsewhere (empty voxels too)."""
    grid = Voxelizer(bounds, size)(points, named[..., None].expand(-1, -1, 3))
    return (grid[:, COLOR.start] > 0).float()  # the voxel's mean "colour" channel, 2 * share - 1


def named_voxel_loss(logits: torch.Tensor, targets: torch.Tensor, voxels: torch.Tensor, known: torch.Tensor):
    """Binary cross-entropy over the occupied voxels of the samples whose demos have palette images
    (`known` (B,) bool); 0 when none has."""
    mask = (voxels[:, OCCUPANCY] > 0) & known[:, None, None, None]
    if not mask.any():
        return logits.sum() * 0.0
    return F.binary_cross_entropy_with_logits(logits[mask], targets[mask])
