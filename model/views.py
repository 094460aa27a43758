"""Virtual views (RVT's idea): the point cloud rendered orthographically onto the faces of the
scene's cube, a 2D network over the images with the words and the skill code, one translation
heatmap per view, lifted to a 3D point.

Rendering (`render_views`): each view keeps, per pixel, the point nearest its virtual camera (a
z-buffer by scatter-max), `view_size` pixels a side over the scene bounds (1 m / 100 = 1 cm).
A pixel's channels: RGB in [-1, 1], nearness to the camera in [0, 1], the point's world position
scaled into [0, 1] within the bounds, occupancy, and the pixel's own coordinates (so the network
knows where an empty pixel is): `VIEW_CHANNELS`.
Network: a 1x1 conv stem (skip features) -> FiLM on [words, code] -> patches of `view_patch`^2
pixels of every view as tokens (+ proprio, learned positions per view and patch) -> Perceiver IO
with the words and the code as context -> transposed-conv upsample, skip concat, 3x3 conv ->
(`late_film`) -> 3x3 conv -> one heatmap per view (B, V, R, R).
Lifting: a 3D cell's score is the sum of each view's log-probability at the cell's projection, on
an R^3 grid over the bounds (the action resolution: 1 cm at R = 100). The views are trained each
with a cross-entropy at the target's projection. Rotation, gripper and collision come from each
view's features at the target's projection (the chosen cell's at inference), the views'
max-pooled features, the mean latent and the proprioception.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from einops import rearrange, repeat
from torch import nn

from model.bottom import BottomLevel, target_positions
from model.config import ModelConfig
from model.inputs import PROPRIO_DIM
from model.layers import ActionHeads, Conditioning, PerceiverCore, act, apply_film, film_layer
from model.targets import cell_centres, flat_index, flat_to_grid, grid_cells

# Each view: the two world axes of its image (rows, columns), the axis it looks along and from which
# end (+1: the camera stands beyond the upper bound, so the nearest point has the largest value).
VIEWS = {
    "top": ((0, 1), 2, 1.0),
    "front": ((1, 2), 0, 1.0),
    "back": ((1, 2), 0, -1.0),
    "left": ((0, 2), 1, 1.0),
    "right": ((0, 2), 1, -1.0),
}
VIEW_CHANNELS = 10  # RGB 3, nearness 1, world position 3, occupancy 1, pixel coordinates 2


def render_views(
    points: torch.Tensor, colors: torch.Tensor, bounds, size: int, views: tuple[str, ...]
) -> torch.Tensor:
    """points (B, N, 3) world metres, colors (B, N, 3) in [0, 1] -> images (B, V, 10, R, R): each view
    keeps per pixel the point nearest its camera; points outside the bounds are dropped."""
    batch, count = points.shape[:2]
    bounds = torch.as_tensor(bounds, dtype=points.dtype, device=points.device)
    low, extent = bounds[:3], bounds[3:] - bounds[:3]
    unit = (points - low) / extent  # (B, N, 3) in [0, 1) inside the bounds
    inside = ((unit >= 0) & (unit < 1)).all(-1) & torch.isfinite(points).all(-1)
    cells = (unit * size).long().clamp(0, size - 1)
    pixels = size * size
    keys, nearness = [], []
    for v, name in enumerate(views):
        (row, column), along, sign = VIEWS[name]
        key = cells[..., row] * size + cells[..., column]  # (B, N)
        keys.append(key + (torch.arange(batch, device=points.device)[:, None] * len(views) + v) * pixels)
        nearness.append(unit[..., along] if sign > 0 else 1 - unit[..., along])
    key = torch.stack(keys, 1)[inside[:, None].expand(-1, len(views), -1)]  # (M,) over every view
    near = torch.stack(nearness, 1)[inside[:, None].expand(-1, len(views), -1)]
    total = batch * len(views) * pixels
    best = torch.full((total,), -1.0, dtype=points.dtype, device=points.device)
    best.scatter_reduce_(0, key, near, reduce="amax")
    winner = near >= best[key]  # the nearest point of its pixel (ties: the channel-wise max of them)
    features = torch.cat([colors * 2 - 1, unit], dim=-1)  # (B, N, 6)
    features = repeat(features, "b n c -> b v n c", v=len(views))[inside[:, None].expand(-1, len(views), -1)]
    image = torch.full((total, 6), -2.0, dtype=points.dtype, device=points.device)
    image.scatter_reduce_(0, key[winner, None].expand(-1, 6), features[winner], reduce="amax")
    occupied = best >= 0
    image = torch.where(occupied[:, None], image, torch.zeros_like(image))
    image = rearrange(image, "(b v h w) c -> b v c h w", b=batch, v=len(views), h=size)
    occupancy = rearrange(occupied.to(points.dtype), "(b v h w) -> b v 1 h w", b=batch, v=len(views), h=size)
    depth = rearrange(best.clamp(min=0), "(b v h w) -> b v 1 h w", b=batch, v=len(views), h=size)
    axis = (torch.arange(size, dtype=points.dtype, device=points.device) + 0.5) / size
    rows, columns = torch.meshgrid(axis, axis, indexing="ij")
    coordinates = repeat(torch.stack([rows, columns]), "c h w -> b v c h w", b=batch, v=len(views))
    return torch.cat([image[:, :, :3], depth, image[:, :, 3:], occupancy, coordinates], dim=2)


def project(cells: torch.Tensor, views: tuple[str, ...], size: int) -> torch.Tensor:
    """(B, 3) integer cells of the R^3 grid -> (B, V) flat pixel indices in each view's image."""
    return torch.stack(
        [cells[:, VIEWS[name][0][0]] * size + cells[:, VIEWS[name][0][1]] for name in views], dim=1
    )


def lift(heatmaps: torch.Tensor, views: tuple[str, ...]) -> torch.Tensor:
    """(B, V, R, R) per-view logits -> (B, R, R, R) 3D scores: the sum over views of each view's
    log-probability at the cell's projection."""
    logp = heatmaps.flatten(2).log_softmax(-1).view_as(heatmaps)
    size = heatmaps.shape[-1]
    total = torch.zeros(heatmaps.shape[0], size, size, size, dtype=heatmaps.dtype, device=heatmaps.device)
    for v, name in enumerate(views):
        (row, column), _, _ = VIEWS[name]
        missing = ({0, 1, 2} - {row, column}).pop()
        total = total + logp[:, v].unsqueeze(1 + missing)
    return total


class VirtualViewsPolicy(BottomLevel):
    def __init__(self, cfg: ModelConfig):
        super().__init__(cfg)
        size, patch, feat, dim = cfg.view_size, cfg.view_patch, cfg.voxel_feature_dim, cfg.latent_dim
        self.views = tuple(cfg.views)
        side = size // patch
        self.side = side
        bounds = torch.tensor(cfg.bounds, dtype=torch.float32)
        self.register_buffer("low", bounds[:3], persistent=False)
        self.register_buffer("cell", (bounds[3:] - bounds[:3]) / size, persistent=False)
        self.conditioning = Conditioning(
            cfg.language_dim, cfg.skill_embed_dim, dim, cfg.use_language, cfg.use_skill
        )
        condition_dim = self.conditioning.condition_dim
        self.proprio = nn.Sequential(nn.Linear(PROPRIO_DIM, feat), act())
        self.stem = nn.Sequential(nn.Conv2d(VIEW_CHANNELS, feat, kernel_size=1), act())
        self.film = film_layer(condition_dim, feat) if cfg.film and condition_dim else None
        self.late_film = film_layer(condition_dim, feat) if cfg.late_film and condition_dim else None
        self.patchify = nn.Sequential(nn.Conv2d(feat, feat, kernel_size=patch, stride=patch), act())
        self.pos_embedding = nn.Parameter(torch.randn(len(self.views) * side * side, feat * 2) * 0.02)
        self.to_tokens = nn.Linear(feat * 2, dim)
        self.core = PerceiverCore(
            dim, cfg.latents, cfg.self_attention_layers, cfg.heads, cfg.head_dim, cfg.cross_heads, cfg.dropout
        )
        self.upsample = nn.Sequential(nn.ConvTranspose2d(dim, feat, kernel_size=patch, stride=patch), act())
        self.final_conv = nn.Sequential(nn.Conv2d(feat * 2, feat, kernel_size=3, padding=1), act())
        self.heatmap_conv = nn.Conv2d(feat, 1, kernel_size=3, padding=1)
        self.heads = ActionHeads(2 * len(self.views) * feat + dim + feat, feat, cfg.rotation_bins)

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
        cfg, size, count = self.cfg, self.cfg.view_size, len(self.views)
        context, context_mask, condition = self.conditioning(lang_tokens, lang_mask, skill)
        proprio_features = self.proprio(proprio)
        images = render_views(points, colors, cfg.bounds, size, self.views)  # (B, V, C, R, R)

        per_view = lambda c: None if c is None else repeat(c, "b c -> (b v) c", v=count)  # noqa: E731
        skip = self.stem(rearrange(images, "b v c h w -> (b v) c h w"))  # (B V, F, R, R)
        features = apply_film(self.film, skip, per_view(condition))
        patches = rearrange(self.patchify(features), "(b v) c h w -> b (v h w) c", b=batch)
        low_dim = repeat(proprio_features, "b c -> b n c", n=patches.shape[1])
        tokens = self.to_tokens(torch.cat([patches, low_dim], dim=-1) + self.pos_embedding)
        decoded, latents = self.core(tokens, context, context_mask)
        grid = rearrange(decoded, "b (v h w) c -> (b v) c h w", v=count, h=self.side)
        upsampled = self.final_conv(torch.cat([self.upsample(grid), skip], dim=1))
        upsampled = apply_film(self.late_film, upsampled, per_view(condition))
        heatmaps = rearrange(self.heatmap_conv(upsampled), "(b v) 1 h w -> b v h w", b=batch)
        translation = lift(heatmaps, self.views)

        cells = (
            grid_cells(focus.float(), self.low, self.cell, size)
            if focus is not None
            else flat_to_grid(translation.flatten(1).argmax(1), size)
        )
        features = rearrange(upsampled, "(b v) c h w -> b v c (h w)", b=batch)
        index = repeat(project(cells, self.views, size), "b v -> b v c 1", c=features.shape[2])
        at_point = rearrange(features.gather(3, index), "b v c 1 -> b (v c)")
        pooled = torch.cat(
            [
                at_point,
                rearrange(features.amax(-1), "b v c -> b (v c)"),
                latents.mean(dim=1),
                proprio_features,
            ],
            dim=-1,
        )
        return {
            "translation": translation,
            "translation_low": self.low.expand(batch, 3),
            "translation_cell": self.cell.expand(batch, 3),
            "view_heatmaps": heatmaps,
            "views": images,
            **self.heads(pooled),
        }

    def loss(self, outputs: dict, targets: dict) -> tuple[dict, dict]:
        """Cross-entropy over each view's pixels at the target's projection (summed over the views), and the heads'."""
        size = self.cfg.view_size
        heatmaps = outputs["view_heatmaps"]
        cells = grid_cells(target_positions(targets, heatmaps.shape[0]), self.low, self.cell, size)
        pixels = project(cells, self.views, size)  # (B, V)
        per_view = F.cross_entropy(
            rearrange(heatmaps, "b v h w -> (b v) (h w)"), pixels.flatten(), reduction="none"
        )
        result = {
            "translation": per_view.view(pixels.shape).mean(0).sum(),
            **ActionHeads.losses(outputs, targets),
        }
        result["total"] = sum(result.values())
        flat = flat_index(cells, size)
        view_accuracy = float((heatmaps.flatten(2).argmax(-1) == pixels).float().mean())
        return result, {
            "translation_accuracy": float(
                (outputs["translation"].flatten(1).argmax(1) == flat).float().mean()
            ),
            "view_accuracy": view_accuracy,
        }

    def snap(self, positions: torch.Tensor) -> torch.Tensor:
        """The centre of the R^3 cell holding each position."""
        return cell_centres(
            grid_cells(positions, self.low, self.cell, self.cfg.view_size), self.low, self.cell
        )
