"""Coarse-to-fine voxels (C2F-ARM's idea): a coarse grid over the whole scene chooses where to look,
a second grid of the same size zoomed around that choice places the action within it.

Each level is PerAct's voxel Perceiver IO (model/policy.py `VoxelLevel`) or C2F-ARM's 3D U-Net
(model/unet.py `UNetLevel`), as `c2f_networks` says, with weights of its own, each conditioned on
the words and the skill code (FiLM and context tokens). The coarse grid spans
the scene bounds in `c2f_voxels`^3 cells; the fine grid spans `c2f_extent` metres a side around
the focus, in as many cells (the action resolution: `c2f_extent / c2f_voxels`). The fine level's
points are given relative to its corner, in units of its extent, so it reads every crop alike.
In training the focus is the target position moved by up to one coarse cell along each axis
(`c2f_focus_noise`: the fine level learns to place from an imperfect coarse choice); at
inference it is the centre of the coarse heatmap's best cell. Rotation, gripper and collision
are read from the fine level: its features at the focus cell (the target's in training, the
chosen one at inference), its pooled features, both levels' mean latents and the proprioception.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from model.bottom import BottomLevel, target_positions
from model.config import ModelConfig
from model.inputs import PROPRIO_DIM
from model.layers import ActionHeads, Conditioning, act
from model.named import (
    NAMED_WORDS,
    NamedVoxels,
    named_channels,
    named_distribution,
    named_keypoints,
    named_point_error,
    named_voxel_loss,
)
from model.policy import SpatialSoftmax3D, VoxelLevel, accuracy
from model.targets import cell_centres, flat_index, flat_to_grid, grid_cells
from model.unet import UNetLevel
from model.voxel import CHANNELS, Voxelizer


class CoarseToFinePolicy(BottomLevel):
    def __init__(self, cfg: ModelConfig):
        super().__init__(cfg)
        size, feat, dim = cfg.c2f_voxels, cfg.voxel_feature_dim, cfg.latent_dim
        bounds = torch.tensor(cfg.bounds, dtype=torch.float32)
        self.register_buffer("low", bounds[:3], persistent=False)
        self.register_buffer("coarse_cell", (bounds[3:] - bounds[:3]) / size, persistent=False)
        self.register_buffer("fine_cell", torch.full((3,), cfg.c2f_extent / size), persistent=False)
        self.coarse_voxelizer = Voxelizer(cfg.bounds, size)
        self.fine_voxelizer = Voxelizer((0.0, 0.0, 0.0, 1.0, 1.0, 1.0), size)  # crop-relative points
        self.conditioning = Conditioning(
            cfg.language_dim, cfg.skill_embed_dim, dim, cfg.use_language, cfg.use_skill
        )
        self.proprio = nn.Sequential(nn.Linear(PROPRIO_DIM, feat), act())
        condition_dim = self.conditioning.condition_dim
        self.named = NamedVoxels(dim, feat, cfg.heads, cfg.head_dim) if cfg.named_voxels else None

        def level(index: int, network: str) -> nn.Module:
            if network == "perceiver":
                return VoxelLevel(cfg, size, cfg.c2f_patch, condition_dim)
            named = self.named is not None and index == 0  # the coarse level reads the named channels
            return UNetLevel(
                cfg,
                size,
                condition_dim,
                CHANNELS + NAMED_WORDS * named,
                named_points=NAMED_WORDS * (named and cfg.named_keypoints),
            )

        self.coarse, self.fine = (level(index, network) for index, network in enumerate(cfg.c2f_networks))
        self.spatial_softmax = SpatialSoftmax3D(size)
        self.heads = ActionHeads(feat * 5 + 2 * dim + feat, feat, cfg.rotation_bins, cfg.hover_classes)

    def forward(
        self,
        points: torch.Tensor,
        colors: torch.Tensor,
        proprio: torch.Tensor,
        lang_tokens: torch.Tensor | None = None,
        lang_mask: torch.Tensor | None = None,
        skill: torch.Tensor | None = None,
        focus: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        batch = self.check_inputs(points, colors, proprio, lang_tokens, lang_mask, skill)
        cfg, size = self.cfg, self.cfg.c2f_voxels
        context, context_mask, condition = self.conditioning(lang_tokens, lang_mask, skill)
        proprio_features = self.proprio(proprio)

        coarse_voxels = self.coarse_voxelizer(points, colors)
        coarse_input, named, word_points = coarse_voxels, {}, {}
        # each named word's voxels: more input channels, and with named_keypoints a point; taught by
        # their own loss only, since the action's loss pulls such points to the answer, off the objects
        if self.named is not None:
            logits, presence = self.named(coarse_voxels, context, context_mask)
            distribution, said = named_distribution(logits, coarse_voxels).detach(), presence.detach()
            named = {
                "coarse_named": logits,
                "coarse_named_presence": presence,
                "coarse_named_distribution": distribution,
            }
            coarse_input = torch.cat([coarse_voxels, named_channels(distribution, said)], dim=1)
            if cfg.named_keypoints:
                word_points = {"named_points": named_keypoints(distribution, said, coarse_voxels)}
        coarse, _, coarse_latents = self.coarse(
            coarse_input, proprio_features, context, context_mask, condition, **word_points
        )
        if focus is None:  # inference: the centre of the coarse heatmap's best cell
            best = flat_to_grid(coarse.flatten(1).argmax(1), size)
            centre = cell_centres(best, self.low, self.coarse_cell)
        else:  # training: the target, moved by up to `c2f_focus_noise` coarse cells along each axis
            jitter = (
                (torch.rand(batch, 3, device=points.device) * 2 - 1) * cfg.c2f_focus_noise * self.coarse_cell
            )
            centre = focus.float() + jitter
        crop_low = centre - cfg.c2f_extent / 2  # (B, 3)

        relative = (points - crop_low[:, None]) / cfg.c2f_extent
        fine_voxels = self.fine_voxelizer(relative, colors)
        fine, features, fine_latents = self.fine(
            fine_voxels, proprio_features, context, context_mask, condition
        )

        cell = self.fine_cell.expand(batch, 3)
        # the heads read the fine features where the action is: the target's cell in training
        where = (
            grid_cells(focus.float(), crop_low, cell, size)
            if focus is not None
            else flat_to_grid(fine.flatten(1).argmax(1), size)
        )
        at_point = features.flatten(2).gather(
            2, flat_index(where, size)[:, None, None].expand(-1, features.shape[1], 1)
        )
        pooled = torch.cat(
            [
                at_point[..., 0],
                self.spatial_softmax(features),
                features.amax(dim=(2, 3, 4)),
                fine_latents.mean(dim=1),
                coarse_latents.mean(dim=1),
                proprio_features,
            ],
            dim=-1,
        )
        return {
            "translation": fine,
            "translation_low": crop_low,
            "translation_cell": cell,
            "coarse": coarse,
            "coarse_low": self.low.expand(batch, 3),
            "coarse_cell": self.coarse_cell.expand(batch, 3),
            "coarse_voxels": coarse_voxels,
            **named,
            "voxels": fine_voxels,
            **self.heads(pooled),
        }

    def loss(self, outputs: dict, targets: dict) -> tuple[dict, dict]:
        """Cross-entropy over each level's cells against the one holding the target (the fine
        level's target is always inside its crop in training: the focus is within one coarse cell
        of it) and the heads'."""
        size = self.cfg.c2f_voxels
        position = target_positions(targets, outputs["translation"].shape[0])
        flat = {
            level: flat_index(
                grid_cells(position, outputs[f"{level}_low"], outputs[f"{level}_cell"], size), size
            )
            for level in ("coarse", "translation")
        }
        result = {
            "translation_coarse": F.cross_entropy(outputs["coarse"].flatten(1), flat["coarse"]),
            "translation": F.cross_entropy(outputs["translation"].flatten(1), flat["translation"]),
            **ActionHeads.losses(outputs, targets),
        }
        named = {}
        if "coarse_named" in outputs and "named" in targets:
            result["named_voxels"] = self.cfg.named_voxels * named_voxel_loss(
                outputs["coarse_named"],
                outputs["coarse_named_presence"],
                targets["named"],
                outputs["coarse_voxels"],
                targets["named_known"],
            )
            named = named_point_error(
                outputs["coarse_named_distribution"],
                targets["named"],
                outputs["coarse_voxels"],
                targets["named_known"],
                outputs["coarse_cell"] * size,
            )
        result["total"] = sum(result.values())
        coarse_accuracy = float((outputs["coarse"].flatten(1).argmax(1) == flat["coarse"]).float().mean())
        return result, {
            "translation_accuracy": accuracy(outputs, flat["translation"]),
            "coarse_accuracy": coarse_accuracy,
            **named,
        }

    def snap(self, positions: torch.Tensor) -> torch.Tensor:
        """The centre of the fine cell holding each position, the fine grid around the centre of
        the coarse cell that holds it (a perfect coarse choice)."""
        size, batch = self.cfg.c2f_voxels, positions.shape[0]
        centre = cell_centres(
            grid_cells(positions, self.low, self.coarse_cell, size), self.low, self.coarse_cell
        )
        crop_low = centre - self.cfg.c2f_extent / 2
        cell = self.fine_cell.expand(batch, 3)
        return cell_centres(grid_cells(positions, crop_low, cell, size), crop_low, cell)
