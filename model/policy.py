"""The bottom level: PerAct's Perceiver IO policy over a voxel grid, conditioned on language and skill.

voxels (B, 10, D, D, D) -> 1x1x1 conv (skip features) -> FiLM on [mean-pooled language, skill] ->
3D-conv patches (B, (D/p)^3, F) + tiled proprio + learned 3D positions -> sequence
[voxel tokens, 77 language tokens, 1 skill token] -> Perceiver IO (cross-attention into
latents, self-attention layers, cross-attention back to the voxel tokens) -> transposed-conv
upsample, skip concat, 3D conv -> (`late_film`: FiLM on the same condition) -> 3D conv ->
translation logits (B, D, D, D); spatial softmax + max-pool of the same features -> MLP ->
rotation (B, 3, bins), gripper (B, 2), collision (B, 2) (and, with hover heights, the hover class).
Measured and left off (the lab tag `lab/before-prune-48` keeps them): attention-pooled language,
voxel tokens cross-attending to the words, dense word-to-voxel matching, a per-token timestep
embedding, a sub-voxel offset head, Gaussian translation targets (docs/lab/language.md, training.md).

`use_language` / `use_skill` switch the inputs off for the ablations; switched-off inputs are
ignored, not required.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from einops import rearrange, repeat
from torch import nn

from model.config import ModelConfig
from model.voxel import CHANNELS

PROPRIO_DIM = 4  # gripper open, two finger joints, timestep (PerAct's low-dimensional state)
SPATIAL_SOFTMAX_TEMPERATURE = 0.01  # PerAct's SpatialSoftmax3D
LEAKY_SLOPE = 0.02  # PerAct's LeakyReLU slope
# oneDNN's 3D convolutions run a training step about 1.4x faster on this CPU when weights and
# inputs are channels-last (docs/benchmarks.md, "Channels-last 3D convolutions"); the maths is the same.
CONV_FORMAT = torch.channels_last_3d


def _act() -> nn.Module:
    return nn.LeakyReLU(LEAKY_SLOPE)


class Attention(nn.Module):
    """Pre-norm multi-head attention: x (B, N, dim) attends over context (B, M, context_dim) -> (B, N, dim).

    Without a context it is self-attention. `mask` (B, M) bool marks the context entries that
    may be attended to (False = padding).
    """

    def __init__(self, dim: int, context_dim: int | None = None, heads: int = 1, dim_head: int = 64,
                 dropout: float = 0.0):
        super().__init__()
        inner = heads * dim_head
        self.heads, self.dropout = heads, dropout
        self.norm = nn.LayerNorm(dim)
        self.norm_context = nn.LayerNorm(context_dim) if context_dim is not None else None
        self.to_q = nn.Linear(dim, inner, bias=False)
        self.to_kv = nn.Linear(context_dim or dim, inner * 2, bias=False)
        self.to_out = nn.Linear(inner, dim)

    def forward(self, x: torch.Tensor, context: torch.Tensor | None = None,
                mask: torch.Tensor | None = None) -> torch.Tensor:
        x = self.norm(x)
        context = x if context is None else self.norm_context(context)
        q = self.to_q(x)
        k, v = self.to_kv(context).chunk(2, dim=-1)
        q, k, v = (rearrange(t, "b n (h d) -> b h n d", h=self.heads) for t in (q, k, v))
        attn_mask = rearrange(mask, "b m -> b 1 1 m") if mask is not None else None
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask,
                                             dropout_p=self.dropout if self.training else 0.0)
        return self.to_out(rearrange(out, "b h n d -> b n (h d)"))


class FeedForward(nn.Module):
    """Pre-norm MLP (B, N, dim) -> (B, N, dim)."""

    def __init__(self, dim: int, mult: int = 4, dropout: float = 0.0):
        super().__init__()
        self.net = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, dim * mult), nn.GELU(), nn.Dropout(dropout),
                                 nn.Linear(dim * mult, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class SpatialSoftmax3D(nn.Module):
    """Expected grid coordinates in [-1, 1] of each channel's softmax: (B, C, D, D, D) -> (B, C * 3)."""

    def __init__(self, size: int, temperature: float = SPATIAL_SOFTMAX_TEMPERATURE):
        super().__init__()
        axis = torch.linspace(-1.0, 1.0, size)
        grid = torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), dim=-1)
        self.register_buffer("grid", rearrange(grid, "x y z k -> (x y z) k"), persistent=False)
        self.temperature = temperature

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        weights = (rearrange(features, "b c x y z -> b c (x y z)") / self.temperature).softmax(dim=-1)
        return rearrange(weights @ self.grid, "b c k -> b (c k)")


def _film_layer(condition_dim: int, channels: int) -> nn.Linear:
    """condition -> per-channel (scale, shift), zero-initialised: it starts as the identity, so
    conditioning is learned, not noise."""
    layer = nn.Linear(condition_dim, channels * 2)
    nn.init.zeros_(layer.weight)
    nn.init.zeros_(layer.bias)
    return layer


def _apply_film(layer: nn.Linear | None, features: torch.Tensor, condition: torch.Tensor | None) -> torch.Tensor:
    """features (B, C, X, Y, Z) * (1 + scale) + shift, or unchanged without a layer."""
    if layer is None:
        return features
    scale, shift = rearrange(layer(condition), "b (two c) -> two b c 1 1 1", two=2)
    return features * (1 + scale) + shift


def mean_pool(lang: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Language tokens (B, T, dim) + mask (B, T) -> their masked mean (B, dim): the FiLM condition's words."""
    weights = rearrange(mask.to(lang.dtype), "b n -> b n 1")
    return (lang * weights).sum(dim=1) / weights.sum(dim=1).clamp(min=1.0)


class PerceiverPolicy(nn.Module):
    """PerAct's Perceiver IO, sized by `ModelConfig`.

    forward(voxels (B, 10, D, D, D), proprio (B, 4), lang_tokens (B, 77, 512), lang_mask (B, 77) bool,
    skill (B, skill_embed_dim)) -> {"translation": (B, D, D, D), "rotation": (B, 3, bins),
    "gripper": (B, 2), "collision": (B, 2)} (all logits).
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        cfg.validate()
        self.cfg = cfg
        feat, dim, size, patch, side = (cfg.voxel_feature_dim, cfg.latent_dim, cfg.voxel_size, cfg.patch_size,
                                        cfg.tokens_per_side)

        self.input_conv = nn.Sequential(nn.Conv3d(CHANNELS, feat, kernel_size=1), _act())
        # FiLM: early conditioning of the voxel features (docs/architecture.md: late fusion alone grounds language
        # far too slowly on a CPU budget).
        condition_dim = (dim if cfg.use_language else 0) + (cfg.skill_embed_dim if cfg.use_skill else 0)
        self.film = _film_layer(condition_dim, feat) if cfg.film and condition_dim else None
        # and late, on the features the translation heatmap is read from (`late_film`)
        self.late_film = _film_layer(condition_dim, feat) if cfg.late_film and condition_dim else None

        self.patchify = nn.Sequential(nn.Conv3d(feat, feat, kernel_size=patch, stride=patch), _act())
        self.proprio = nn.Sequential(nn.Linear(PROPRIO_DIM, feat), _act())
        self.pos_embedding = nn.Parameter(torch.randn(side ** 3, feat * 2) * 0.02)
        self.to_tokens = nn.Linear(feat * 2, dim)
        self.lang_proj = nn.Linear(cfg.language_dim, dim) if cfg.use_language else None
        self.skill_proj = nn.Linear(cfg.skill_embed_dim, dim) if cfg.use_skill else None

        self.latents = nn.Parameter(torch.randn(cfg.latents, dim) * 0.02)
        self.encoder_attn = Attention(dim, dim, heads=cfg.cross_heads, dim_head=cfg.head_dim, dropout=cfg.dropout)
        self.encoder_ff = FeedForward(dim, dropout=cfg.dropout)
        self.layers = nn.ModuleList([
            nn.ModuleList([Attention(dim, heads=cfg.heads, dim_head=cfg.head_dim, dropout=cfg.dropout),
                           FeedForward(dim, dropout=cfg.dropout)])
            for _ in range(cfg.self_attention_layers)])
        self.decoder_attn = Attention(dim, dim, heads=cfg.cross_heads, dim_head=cfg.head_dim, dropout=cfg.dropout)

        self.upsample = nn.Sequential(nn.ConvTranspose3d(dim, feat, kernel_size=patch, stride=patch), _act())
        self.final_conv = nn.Sequential(nn.Conv3d(feat * 2, feat, kernel_size=cfg.final_conv_kernel,
                                                  padding=cfg.final_conv_kernel // 2), _act())
        self.translation_conv = nn.Conv3d(feat, 1, kernel_size=3, padding=1)
        self.spatial_softmax = SpatialSoftmax3D(size)
        # PerAct: (spatial softmax xyz + max-pool) per channel -> 256 -> 64 -> logits, i.e. 4F -> 4F -> F.
        # We also give the head the mean latent and the proprioception: from the pooled voxel
        # features alone a small model could not tell the gripper and collision targets apart.
        head_in = feat * 4 + dim + feat
        self.head = nn.Sequential(nn.Linear(head_in, feat * 4), _act(), nn.Linear(feat * 4, feat), _act(),
                                  nn.Linear(feat, cfg.rotation_bins * 3 + 2 + 2))
        # "hover this high above the heatmap's voxel" (class 0: not at all), from the same hidden
        # features as the gripper's head; a separate layer, so a warm start keeps the head's weights
        self.hover_head = nn.Linear(feat, len(cfg.hover_heights) + 1) if cfg.hover_heights else None
        for module in self.modules():  # load_state_dict copies into these, keeping the layout
            if isinstance(module, (nn.Conv3d, nn.ConvTranspose3d)):
                module.weight.data = module.weight.data.contiguous(memory_format=CONV_FORMAT)

    # --- input checks: a wrong shape deep inside the network gives an unreadable error
    def _check(self, name: str, tensor, shape: tuple, why: str = "") -> None:
        if tensor is None:
            raise ValueError(f"{name} is required{why} but was None")
        if not isinstance(tensor, torch.Tensor) or tuple(tensor.shape) != shape:
            got = tuple(tensor.shape) if isinstance(tensor, torch.Tensor) else type(tensor).__name__
            expected = "(" + ", ".join("B" if i == 0 else str(s) for i, s in enumerate(shape)) + ")"
            raise ValueError(f"{name} must have shape {expected} with B={shape[0]}, got {got}")

    def _check_inputs(self, voxels, proprio, lang_tokens, lang_mask, skill) -> int:
        cfg, d = self.cfg, self.cfg.voxel_size
        if not isinstance(voxels, torch.Tensor) or voxels.dim() != 5:
            raise ValueError(f"voxels must be a (B, {CHANNELS}, {d}, {d}, {d}) tensor, got "
                             f"{tuple(voxels.shape) if isinstance(voxels, torch.Tensor) else type(voxels).__name__}")
        batch = voxels.shape[0]
        self._check("voxels", voxels, (batch, CHANNELS, d, d, d))
        self._check("proprio", proprio, (batch, PROPRIO_DIM))
        if cfg.use_language:
            why = " (the config has use_language=True)"
            self._check("lang_tokens", lang_tokens, (batch, cfg.language_tokens, cfg.language_dim), why)
            self._check("lang_mask", lang_mask, (batch, cfg.language_tokens), why)
        if cfg.use_skill:
            self._check("skill", skill, (batch, cfg.skill_embed_dim), " (the config has use_skill=True)")
        return batch

    def forward(self, voxels: torch.Tensor, proprio: torch.Tensor, lang_tokens: torch.Tensor | None = None,
                lang_mask: torch.Tensor | None = None, skill: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        batch = self._check_inputs(voxels, proprio, lang_tokens, lang_mask, skill)
        side = cfg.tokens_per_side

        skip = self.input_conv(voxels.contiguous(memory_format=CONV_FORMAT))  # (B, F, D, D, D)

        extra_tokens, extra_mask, condition = [], [], []
        if cfg.use_language:
            lang_mask = lang_mask.bool()
            lang = self.lang_proj(lang_tokens)  # (B, 77, dim)
            condition.append(mean_pool(lang, lang_mask))
            extra_tokens.append(lang)
            extra_mask.append(lang_mask)
        if cfg.use_skill:
            condition.append(skill)
            extra_tokens.append(rearrange(self.skill_proj(skill), "b c -> b 1 c"))
            extra_mask.append(torch.ones(batch, 1, dtype=torch.bool, device=voxels.device))

        condition = torch.cat(condition, dim=-1) if condition else None
        features = _apply_film(self.film, skip, condition)

        patches = rearrange(self.patchify(features), "b c x y z -> b (x y z) c")  # (B, N, F)
        low_dim = self.proprio(proprio)  # (B, F)
        low_dim = repeat(low_dim, "b c -> b n c", n=patches.shape[1])
        tokens = self.to_tokens(torch.cat([patches, low_dim], dim=-1) + self.pos_embedding)  # (B, N, dim)

        sequence = torch.cat([tokens, *extra_tokens], dim=1)
        mask = None
        if cfg.use_language:  # voxel tokens are always real, so no query ever sees an empty context
            voxel_mask = torch.ones(batch, tokens.shape[1], dtype=torch.bool, device=voxels.device)
            mask = torch.cat([voxel_mask, *extra_mask], dim=1)

        latents = repeat(self.latents, "n c -> b n c", b=batch)
        latents = latents + self.encoder_attn(latents, sequence, mask=mask)
        latents = latents + self.encoder_ff(latents)
        for attn, ff in self.layers:
            latents = latents + attn(latents)
            latents = latents + ff(latents)
        # PerAct decodes with the input tokens as queries and no residual; the skip concat below
        # brings the local detail back.
        decoded = self.decoder_attn(tokens, latents)  # (B, N, dim)

        grid = rearrange(decoded, "b (x y z) c -> b c x y z", x=side, y=side, z=side)
        upsampled = self.final_conv(torch.cat([self.upsample(grid), skip], dim=1))  # (B, F, D, D, D)
        upsampled = _apply_film(self.late_film, upsampled, condition)
        translation = rearrange(self.translation_conv(upsampled), "b 1 x y z -> b x y z")

        pooled = torch.cat([self.spatial_softmax(upsampled), upsampled.amax(dim=(2, 3, 4)), latents.mean(dim=1),
                            low_dim[:, 0]], dim=-1)
        hidden = self.head[:-1](pooled)
        logits = self.head[-1](hidden)
        bins = cfg.rotation_bins * 3
        outputs = {
            "translation": translation,
            "rotation": rearrange(logits[:, :bins], "b (r k) -> b r k", r=3),
            "gripper": logits[:, bins:bins + 2],
            "collision": logits[:, bins + 2:bins + 4],
        }
        if self.hover_head is not None:
            outputs["hover"] = self.hover_head(hidden)  # (B, heights + 1)
        return outputs


def losses(outputs: dict[str, torch.Tensor], targets: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Cross-entropy per head and their sum, equally weighted (PerAct).

    targets: "translation" (B,) flat voxel index x * D^2 + y * D + z (the (B, D, D, D) layout),
    "rotation" (B, 3) bin per Euler axis, "gripper" (B,), "collision" (B,) class indices.
    The rotation loss is the sum over the three axes, as PerAct's.
    With a "hover" output, targets["hover"] (B,) is the hover class (model/targets.py, `hover_target`).
    """
    batch = outputs["translation"].shape[0]
    expected = {"translation": (batch,), "rotation": (batch, 3), "gripper": (batch,), "collision": (batch,)}
    for name, shape in expected.items():
        target = targets.get(name)
        if target is None or tuple(target.shape) != shape:
            got = None if target is None else tuple(target.shape)
            raise ValueError(f"target {name!r} must have shape {shape}, got {got}")
    result = {
        "translation": F.cross_entropy(rearrange(outputs["translation"], "b x y z -> b (x y z)"),
                                       targets["translation"].long()),
        "rotation": sum(F.cross_entropy(outputs["rotation"][:, axis], targets["rotation"][:, axis].long())
                        for axis in range(3)),
        "gripper": F.cross_entropy(outputs["gripper"], targets["gripper"].long()),
        "collision": F.cross_entropy(outputs["collision"], targets["collision"].long()),
    }
    if "hover" in outputs:
        if targets.get("hover") is None or tuple(targets["hover"].shape) != (batch,):
            raise ValueError(f"target 'hover' must have shape {(batch,)} for a model with hover heights")
        result["hover"] = F.cross_entropy(outputs["hover"], targets["hover"].long())
    result["total"] = sum(result.values())
    return result
