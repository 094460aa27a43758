"""Named voxels: which voxels of the coarse grid hold each colour the instruction names, and where.

Per colour word of the instruction, in the order they are said (up to NAMED_WORDS), a head gives a
distribution over the occupied voxels of the coarse grid: where that word's colour is painted. Each
word's channel is conditioned on its own reading of the word tokens (a learned query per word,
attending to them, sets that channel's FiLM), since "the red block toward the blue target" and "the
blue block toward the red target" differ only in the order; the same query says whether the word
is there at all. The distributions enter the coarse network as more input channels, and with
`named_keypoints` each word's distribution gives a point (its mean) from which every voxel reads
its offset (model/keypoints.py `RelativeFeatures`). Taught by the demos' palette images
(sim/demo.py: per pixel, which nameable colour is painted there): a voxel holds a word's colour
when most of its points are painted it. Why: a target set by two named objects ("behind the red
block, away from the blue target") is a function of their two positions, which learned keypoints
did not find (docs/lab/grounding.md rows 31-37).

NamedVoxels.forward(voxels (B, 10, D, D, D), context (B, M, dim), context_mask (B, M) | None)
-> (logits (B, NAMED_WORDS, D, D, D), presence logits (B, NAMED_WORDS)).
"""

from __future__ import annotations

import re

import numpy as np
import torch
import torch.nn.functional as F
from einops import rearrange
from torch import nn

from model.keypoints import EMPTY, mean_position
from model.layers import Attention, act, film_layer
from model.voxel import CHANNELS, COLOR, OCCUPANCY, Voxelizer

NAMED_WORDS = 3  # push_buttons names up to three colours, the relational probe two


class NamedVoxels(nn.Module):
    """forward -> (logits over the grid (B, K, D, D, D): a softmax over the occupied voxels gives
    each word's voxels, presence logits (B, K): whether the instruction says a k-th colour)."""

    def __init__(self, context_dim: int, feat: int, heads: int, dim_head: int):
        super().__init__()
        self.embed = nn.Sequential(nn.Conv3d(CHANNELS, feat, kernel_size=1), act())
        self.queries = nn.Parameter(torch.randn(NAMED_WORDS, feat) * 0.02)
        self.read = Attention(feat, context_dim, heads=heads, dim_head=dim_head)
        self.film = film_layer(feat, feat)  # zero-initialised: each word's channel starts alike
        self.out = nn.Sequential(
            nn.Conv3d(feat, feat, kernel_size=1), act(), nn.Conv3d(feat, 1, kernel_size=1)
        )
        self.presence = nn.Linear(feat, 1)

    def forward(
        self, voxels: torch.Tensor, context: torch.Tensor, context_mask: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        batch = voxels.shape[0]
        queries = self.queries.expand(batch, -1, -1)
        words = queries + self.read(queries, context, mask=context_mask)  # (B, K, F)
        scale, shift = rearrange(self.film(words), "b k (two f) -> two (b k) f 1 1 1", two=2)
        features = self.embed(voxels).repeat_interleave(NAMED_WORDS, dim=0)  # (B K, F, D, D, D)
        logits = self.out(features * (1 + scale) + shift)
        logits = rearrange(logits, "(b k) 1 x y z -> b k x y z", k=NAMED_WORDS)
        return logits, self.presence(words)[..., 0]


def _occupied_logits(logits: torch.Tensor, voxels: torch.Tensor) -> torch.Tensor:
    """Each word's logits over the grid, flattened (B, K, V), empty voxels at EMPTY."""
    return logits.masked_fill(~(voxels[:, OCCUPANCY] > 0)[:, None], EMPTY).flatten(2)


def named_distribution(logits: torch.Tensor, voxels: torch.Tensor) -> torch.Tensor:
    """Each word's softmax over the occupied voxels (B, K, D, D, D); empty voxels get none."""
    return _occupied_logits(logits, voxels).softmax(dim=-1).view_as(logits)


def named_channels(distribution: torch.Tensor, presence: torch.Tensor) -> torch.Tensor:
    """The coarse network's named input channels (B, K, D, D, D) in [0, 1]: each word's distribution
    over its peak, times the chance the word is said."""
    peak = distribution.flatten(2).amax(-1).clamp(min=1e-12)[..., None, None, None]
    return distribution / peak * presence.sigmoid()[..., None, None, None]


def named_keypoints(
    distribution: torch.Tensor, presence: torch.Tensor, voxels: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Each word's point: the mean index position of its distribution over the occupied voxels
    (B, K, 3), in the voxels' index units, and whether the word is said (B, K) in {0, 1}."""
    points = mean_position(distribution, voxels)
    return points, (presence > 0).to(points.dtype)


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


def _occupied_targets(targets: torch.Tensor, voxels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Each word's target voxels among the occupied ones (B, K, V), and how many there are (B, K)."""
    target = (targets * (voxels[:, OCCUPANCY] > 0)[:, None]).flatten(2)
    return target, target.sum(-1)


def named_voxel_loss(
    logits: torch.Tensor,
    presence: torch.Tensor,
    targets: torch.Tensor,
    voxels: torch.Tensor,
    known: torch.Tensor,
) -> torch.Tensor:
    """Over the samples whose demos have palette images (`known` (B,) bool): per word said, the
    KL divergence of its distribution from the uniform one over the occupied voxels holding its
    colour, so its mean, the word's point, is taught to be their centre; and the binary
    cross-entropy of presence against whether any voxel holds the colour. 0 when no sample has
    palette images. Why a distribution, not a per-voxel probability: a block is five of some 500
    occupied voxels, and per-voxel heads spread it thinly or over-called it, so their points fell
    centimetres off the block (docs/lab/grounding.md rows 35-36)."""
    target, mass = _occupied_targets(targets, voxels)
    said = (mass > 0) & known[:, None]
    if not known.any():
        return logits.sum() * 0.0 + presence.sum() * 0.0
    log_p = _occupied_logits(logits, voxels).log_softmax(dim=-1)
    # the KL divergence from the uniform target: 0 when the distribution is it
    divergence = -(target * log_p).sum(-1) / mass.clamp(min=1.0) - mass.clamp(min=1.0).log()  # (B, K)
    located = divergence[said].mean() if said.any() else logits.sum() * 0.0
    present = F.binary_cross_entropy_with_logits(presence[known], (mass[known] > 0).float())
    return located + present


@torch.no_grad()
def named_point_error(
    distribution: torch.Tensor,
    targets: torch.Tensor,
    voxels: torch.Tensor,
    known: torch.Tensor,
    span: torch.Tensor,
) -> dict:
    """How far each said word's point (the mean of its `distribution`) is from the centre of the
    voxels holding its colour, over the samples with palette images (`known` (B,) bool), in metres
    (`span` (B, 3) the grid's size), as {"named_error_m": mean}; {} when the batch has none."""
    target, mass = _occupied_targets(targets, voxels)
    said = (mass > 0) & known[:, None]
    if not said.any():
        return {}
    centre = mean_position(target.view_as(targets), voxels) / mass.clamp(min=1.0)[..., None]
    points = mean_position(distribution, voxels)
    error = ((points - centre) * span[:, None]).norm(dim=-1)  # (B, K)
    return {"named_error_m": float(error[said].mean())}
