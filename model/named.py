"""Named voxels: which voxels of the coarse grid hold each colour the instruction names, and where.

Per colour word of the instruction, in the order they are said (up to NAMED_WORDS), a per-voxel
head predicts which voxels are painted that colour. Each word's channel is conditioned on its own
reading of the word tokens (a learned query per word, attending to them, sets that channel's
FiLM), since "the red block toward the blue target" and "the blue block toward the red target"
differ only in the order. The heads' probabilities enter the coarse network as more input
channels, and with `named_keypoints` each word's voxels give a point (the mean of the voxels it
calls that colour) from which every voxel reads its offset (model/keypoints.py `RelativeFeatures`). Taught by
the demos' palette images (sim/demo.py: per pixel, which nameable colour is painted there): a
voxel holds a word's colour when most of its points are painted it. Why: a target set by two
named objects ("behind the red block, away from the blue target") is a function of their two
positions, which learned keypoints did not find (docs/lab/grounding.md rows 31-36).

NamedVoxels.forward(voxels (B, 10, D, D, D), context (B, M, dim), context_mask (B, M) | None)
-> logits (B, NAMED_WORDS, D, D, D).
"""

from __future__ import annotations

import re

import numpy as np
import torch
import torch.nn.functional as F
from einops import rearrange
from torch import nn

from model.keypoints import mean_position
from model.layers import Attention, act, film_layer
from model.voxel import CHANNELS, COLOR, OCCUPANCY, Voxelizer

NAMED_WORDS = 3  # push_buttons names up to three colours, the relational probe two
PRESENT = 0.5  # a word's voxels are there when at least one voxel is called its colour


class NamedVoxels(nn.Module):
    def __init__(self, context_dim: int, feat: int, heads: int, dim_head: int):
        super().__init__()
        self.embed = nn.Sequential(nn.Conv3d(CHANNELS, feat, kernel_size=1), act())
        self.queries = nn.Parameter(torch.randn(NAMED_WORDS, feat) * 0.02)
        self.read = Attention(feat, context_dim, heads=heads, dim_head=dim_head)
        self.film = film_layer(feat, feat)  # zero-initialised: each word's channel starts alike
        self.out = nn.Sequential(
            nn.Conv3d(feat, feat, kernel_size=1), act(), nn.Conv3d(feat, 1, kernel_size=1)
        )

    def forward(
        self, voxels: torch.Tensor, context: torch.Tensor, context_mask: torch.Tensor | None
    ) -> torch.Tensor:
        batch = voxels.shape[0]
        queries = self.queries.expand(batch, -1, -1)
        words = queries + self.read(queries, context, mask=context_mask)  # (B, K, F)
        scale, shift = rearrange(self.film(words), "b k (two f) -> two (b k) f 1 1 1", two=2)
        features = self.embed(voxels).repeat_interleave(NAMED_WORDS, dim=0)  # (B K, F, D, D, D)
        logits = self.out(features * (1 + scale) + shift)
        return rearrange(logits, "(b k) 1 x y z -> b k x y z", k=NAMED_WORDS)


def named_keypoints(logits: torch.Tensor, voxels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Each word's point: the mean index position of the occupied voxels the head calls its colour's
    (p > 0.5), weighted by that probability -> (B, K, 3) in the voxels' index units, and whether
    the word's voxels are there at all (B, K) in {0, 1} (an instruction naming fewer colours).
    Only the confident voxels: a thousand table voxels at p = 0.01 would outweigh a block's five."""
    probability = logits.sigmoid()
    weights = probability * ((probability > 0.5) & (voxels[:, OCCUPANCY] > 0)[:, None])  # (B, K, D, D, D)
    mass = weights.flatten(2).sum(-1)  # (B, K)
    points = mean_position(weights, voxels) / mass.clamp(min=1e-6)[..., None]
    return points, (mass >= PRESENT).to(points.dtype)


def colour_words(instruction: str, names: list[str]) -> list[str]:
    """The colours of `names` the instruction says, in the order it first says them (whole words)."""
    said = {
        m.start(): name for name in names for m in [re.search(rf"\b{re.escape(name)}\b", instruction)] if m
    }
    return [said[start] for start in sorted(said)][:NAMED_WORDS]


def named_pixels(
    palette: np.ndarray, names: list[str], instruction: str, mapping: dict | None = None
) -> np.ndarray:
    """Per pixel of palette images (..., H, W) (1 + the index in `names` of the colour painted
    there, 0 for none), whether that colour, as shown (`mapping` old name -> new under a colour
    swap), is the instruction's k-th colour word: (..., H, W, NAMED_WORDS) float32 in {0, 1}."""
    shown = [mapping.get(name, name) if mapping else name for name in names]
    words = colour_words(instruction, shown)
    table = np.zeros((len(names) + 1, NAMED_WORDS), dtype=np.float32)
    for k, word in enumerate(words):
        table[1 + shown.index(word), k] = 1.0
    return table[palette.astype(np.int64)]


def named_voxel_targets(points: torch.Tensor, named: torch.Tensor, bounds, size: int) -> torch.Tensor:
    """points (B, N, 3) and their named flags (B, N, NAMED_WORDS) -> (B, NAMED_WORDS, D, D, D):
    1 where most of a voxel's points show that word's colour, 0 elsewhere (empty voxels too)."""
    # the flags ride the voxelizer's three colour channels, each averaged as 2 * share - 1
    assert named.shape[-1] == NAMED_WORDS == COLOR.stop - COLOR.start
    return (Voxelizer(bounds, size)(points, named)[:, COLOR] > 0).float()


def named_voxel_loss(logits: torch.Tensor, targets: torch.Tensor, voxels: torch.Tensor, known: torch.Tensor):
    """Binary cross-entropy over the occupied voxels of the samples whose demos have palette images
    (`known` (B,) bool), every word's channel, the named and the other voxels weighed alike (the
    mean of each side's): a block is five of some 500 occupied voxels, so plain cross-entropy lets
    a head spread a block's probability thinly and call no voxel named (docs/lab/grounding.md row
    35); 0 when no sample has palette images."""
    mask = ((voxels[:, OCCUPANCY] > 0) & known[:, None, None, None])[:, None].expand_as(logits)
    if not mask.any():
        return logits.sum() * 0.0
    losses = F.binary_cross_entropy_with_logits(logits[mask], targets[mask], reduction="none")
    named = targets[mask] > 0.5
    sides = [losses[side].mean() for side in (named, ~named) if side.any()]
    return sum(sides) / len(sides)


def named_voxel_recall(logits: torch.Tensor, targets: torch.Tensor, voxels: torch.Tensor) -> dict:
    """Of the occupied voxels holding a named word's colour, the share the head calls so (p > 0.5),
    as {"named_recall": share}; {} when the batch has none."""
    named = (targets > 0.5) & (voxels[:, OCCUPANCY] > 0)[:, None]
    return {"named_recall": float((logits[named] > 0).float().mean())} if named.any() else {}
