"""A 3D U-Net over one voxel grid, conditioned on language and skill: C2F-ARM's network at each of
its levels, here a drop-in for PerAct's Perceiver level (`model/policy.py` `VoxelLevel`, the same
call and outputs) in the coarse-to-fine bottom level (`c2f_networks`).

Why a convolutional level: its layers are translation-equivariant, so "the cell beside the red
block" is learned once for every place on the table, where the Perceiver's learned positions must
see the block at each place. Shapes, for a D^3 grid and width F:

voxels (B, 10, D, D, D) -> 1x1x1 conv (skip) -> FiLM -> [3D conv, FiLM] at D, then twice a
stride-2 conv (2F at D/2, 4F at D/4) -> bottleneck tokens (B, (D/4)^3, 4F) + learned positions +
proprio -> attention to the word and code tokens, self-attention, feed-forward -> two transposed
convs back up, each concatenated with its encoder stage and convolved -> (each voxel's offsets
from the named words' points, `named_keypoints`: model/keypoints.py) -> late FiLM -> 3D conv ->
translation logits (B, D, D, D). The bottleneck tokens, projected to the latent width, stand in
for the Perceiver's latents.
"""

from __future__ import annotations

import torch
from einops import rearrange, repeat
from torch import nn

from model.config import ModelConfig
from model.keypoints import RelativeFeatures
from model.layers import Attention, FeedForward, act, apply_film, film_layer
from model.policy import CONV_FORMAT, channels_last
from model.voxel import CHANNELS

STAGES = 2  # stride-2 downsamplings: a 20^3 grid's bottleneck is 5^3, each token 4 cells a side


def conv(channels_in: int, channels_out: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv3d(channels_in, channels_out, 3, stride=stride, padding=1), act())


class UNetLevel(nn.Module):
    """One voxel grid read by a 3D U-Net with an attention bottleneck (the module docstring).

    forward(voxels (B, in_channels, D, D, D): the voxelizer's 10 and any the caller adds,
    proprio_features (B, F), context (B, M, dim) | None, context_mask (B, M) | None, condition
    (B, C) | None, named_points: ((B, K, 3), (B, K)) | None: the named words' points and whether
    each is there, for a level built with `named_points=K`) -> (translation logits (B, D, D, D),
    features (B, F, D, D, D), latents (B, (D/4)^3, dim)).
    """

    def __init__(
        self,
        cfg: ModelConfig,
        size: int,
        condition_dim: int,
        in_channels: int = CHANNELS,
        named_points: int = 0,
    ):
        super().__init__()
        if size % 2**STAGES:
            raise ValueError(f"a U-Net level of {size}^3 needs a side divisible by {2**STAGES}")
        feat, dim = cfg.voxel_feature_dim, cfg.latent_dim
        widths = [feat * 2**i for i in range(STAGES + 1)]  # F, 2F, 4F
        bottleneck = widths[-1]
        self.input_conv = nn.Sequential(nn.Conv3d(in_channels, feat, kernel_size=1), act())
        self.encoders = nn.ModuleList(
            [conv(feat, feat)] + [conv(a, b, stride=2) for a, b in zip(widths, widths[1:])]
        )
        # FiLM on the input and after every encoder stage: the words pick out the voxels early, at every scale
        early = cfg.film and condition_dim
        self.films = nn.ModuleList([film_layer(condition_dim, w) for w in [feat, *widths]] if early else [])
        self.late_film = film_layer(condition_dim, feat) if cfg.late_film and condition_dim else None
        self.pos_embedding = nn.Parameter(torch.randn((size // 2**STAGES) ** 3, bottleneck) * 0.02)
        self.proprio = nn.Linear(feat, bottleneck)
        self.context_attn = Attention(bottleneck, dim, heads=cfg.heads, dim_head=cfg.head_dim)
        self.self_attn = Attention(bottleneck, heads=cfg.heads, dim_head=cfg.head_dim)
        self.ff = FeedForward(bottleneck)
        self.to_latents = nn.Linear(bottleneck, dim)
        self.upsamples = nn.ModuleList(
            [
                nn.Sequential(nn.ConvTranspose3d(b, a, kernel_size=2, stride=2), act())
                for a, b in zip(widths, widths[1:])
            ]
        )
        self.decoders = nn.ModuleList([conv(a * 2, a) for a in widths[:-1]])
        self.named_points = RelativeFeatures(feat, named_points) if named_points else None
        self.translation_conv = nn.Conv3d(feat, 1, kernel_size=3, padding=1)
        channels_last(self)

    def _film(self, index: int, features: torch.Tensor, condition: torch.Tensor | None) -> torch.Tensor:
        return apply_film(self.films[index], features, condition) if self.films else features

    def forward(
        self,
        voxels: torch.Tensor,
        proprio_features: torch.Tensor,
        context: torch.Tensor | None,
        context_mask: torch.Tensor | None,
        condition: torch.Tensor | None,
        named_points: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        x = self._film(0, self.input_conv(voxels.contiguous(memory_format=CONV_FORMAT)), condition)
        skips = []
        for index, encoder in enumerate(self.encoders):
            x = self._film(index + 1, encoder(x), condition)
            skips.append(x)
        side = x.shape[-1]
        tokens = rearrange(x, "b c x y z -> b (x y z) c") + self.pos_embedding
        tokens = tokens + repeat(self.proprio(proprio_features), "b c -> b n c", n=tokens.shape[1])
        if context is not None:
            tokens = tokens + self.context_attn(tokens, context, mask=context_mask)
        tokens = tokens + self.self_attn(tokens)
        tokens = tokens + self.ff(tokens)
        x = rearrange(tokens, "b (x y z) c -> b c x y z", x=side, y=side, z=side).contiguous(
            memory_format=CONV_FORMAT
        )
        for upsample, decoder, skip in zip(
            reversed(self.upsamples), reversed(self.decoders), reversed(skips[:-1])
        ):
            x = decoder(torch.cat([upsample(x), skip], dim=1))
        if self.named_points is not None:
            x = self.named_points(x, voxels, *named_points)
        features = apply_film(self.late_film, x, condition)
        translation = rearrange(self.translation_conv(features), "b 1 x y z -> b x y z")
        return translation, features, self.to_latents(tokens)
