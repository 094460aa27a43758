"""A plain image behaviour-cloning policy: a CNN over the cameras' RGB-D images -> the action.

The counterpart of the image-based baseline of the PerAct and Ex-PerAct papers (Image-BC):
no voxels, no skill level. Each camera's RGB-D image goes through one shared CNN whose
feature maps become keypoints by spatial softmax (expected image coordinates per channel,
as in Levine et al.'s visuomotor policies), so positions survive the pooling; the keypoints
of all cameras, the proprioception and the pooled instruction tokens feed an MLP.

It answers with the same heads as the Perceiver policy, so training, losses and the Agent
need nothing new: translation is a factorised heatmap, one logit vector per axis summed
into (B, D, D, D) logits (their softmax is the product of three per-axis distributions).
"""

from __future__ import annotations

import torch
from einops import rearrange
from torch import nn

from model.bottom import BottomLevel, target_positions
from model.config import ModelConfig
from model.inputs import CAMERAS, CHANNELS_PER_CAMERA, PROPRIO_DIM
from model.layers import mean_pool
from model.policy import accuracy, losses, voxel_targets
from model.targets import cell_centres, grid_cells


class SpatialSoftmax(nn.Module):
    """(B, C, H, W) feature maps -> (B, 2C) expected (x, y) in [-1, 1] per channel."""

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        _, _, h, w = features.shape
        attention = rearrange(features, "b c h w -> b c (h w)").softmax(-1)
        ys, xs = torch.meshgrid(
            torch.linspace(-1, 1, h, device=features.device),
            torch.linspace(-1, 1, w, device=features.device),
            indexing="ij",
        )
        grid = torch.stack([xs.flatten(), ys.flatten()], dim=-1)  # (h w, 2)
        return rearrange(attention @ grid, "b c two -> b (c two)")


class ImageBCPolicy(BottomLevel):
    def __init__(self, cfg: ModelConfig, hidden: int = 256):
        super().__init__(cfg)
        bounds = torch.tensor(cfg.bounds, dtype=torch.float32)
        self.register_buffer("low", bounds[:3], persistent=False)
        self.register_buffer("cell", (bounds[3:] - bounds[:3]) / cfg.voxels_per_side, persistent=False)
        layers, previous = [], CHANNELS_PER_CAMERA
        for width in cfg.skill_cnn_channels:
            layers += [nn.Conv2d(previous, width, 3, stride=2, padding=1), nn.GELU()]
            previous = width
        layers += [nn.Conv2d(previous, previous, 3, padding=1)]
        self.cnn = nn.Sequential(*layers)
        self.keypoints = SpatialSoftmax()
        self.language = nn.Linear(cfg.language_dim, hidden) if cfg.use_language else None
        inputs = CAMERAS * 2 * previous + PROPRIO_DIM + (hidden if cfg.use_language else 0)
        bins, d = cfg.rotation_bins, cfg.voxels_per_side
        self.mlp = nn.Sequential(
            nn.Linear(inputs, hidden),
            nn.GELU(),
            nn.Dropout(cfg.dropout),
            nn.Linear(hidden, hidden),
            nn.GELU(),
            nn.Linear(hidden, 3 * d + 3 * bins + 2 + 2),
        )

    def forward(
        self,
        images: torch.Tensor,
        proprio: torch.Tensor,
        lang_tokens: torch.Tensor | None,
        lang_mask: torch.Tensor | None,
    ) -> dict[str, torch.Tensor]:
        """images (B, 16, h, w) the current observation; proprio (B, 4); tokens (B, 77, 512)."""
        batch = images.shape[0]
        per_camera = rearrange(images, "b (n c) h w -> (b n) c h w", n=CAMERAS)
        points = rearrange(self.keypoints(self.cnn(per_camera)), "(b n) k -> b (n k)", b=batch)
        parts = [points, proprio]
        if self.language is not None:
            parts.append(self.language(mean_pool(lang_tokens, lang_mask)))
        out = self.mlp(torch.cat(parts, dim=-1))
        d, bins = self.cfg.voxels_per_side, self.cfg.rotation_bins
        x, y, z = out[:, :d], out[:, d : 2 * d], out[:, 2 * d : 3 * d]
        rest = out[:, 3 * d :]
        translation = x[:, :, None, None] + y[:, None, :, None] + z[:, None, None, :]
        return {
            "translation": translation,
            "translation_low": self.low.expand(batch, 3),
            "translation_cell": self.cell.expand(batch, 3),
            "rotation": rearrange(rest[:, : 3 * bins], "b (r k) -> b r k", r=3),
            "gripper": rest[:, 3 * bins : 3 * bins + 2],
            "collision": rest[:, 3 * bins + 2 :],
        }

    def loss(self, outputs: dict, targets: dict) -> tuple[dict, dict]:
        """The Perceiver's losses on the factorised heatmap's grid."""
        flat = voxel_targets(outputs, target_positions(targets, outputs["translation"].shape[0]))
        return losses(outputs, {**targets, "translation": flat}), {
            "translation_accuracy": accuracy(outputs, flat)
        }

    def snap(self, positions: torch.Tensor) -> torch.Tensor:
        return cell_centres(
            grid_cells(positions, self.low, self.cell, self.cfg.voxels_per_side), self.low, self.cell
        )
