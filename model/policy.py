"""The bottom level: PerAct's Perceiver IO policy over a voxel grid, conditioned on language and skill.

voxels (B, 10, D, D, D) -> 1x1x1 conv (skip features) -> FiLM on [pooled language (mean, or
`language_pool="attention"`: a learned query over the tokens), skill] ->
3D-conv patches (B, (D/p)^3, F) + tiled proprio + learned 3D positions -> sequence
[voxel tokens, 77 language tokens, 1 skill token] -> Perceiver IO (cross-attention into
latents, self-attention layers, cross-attention back to the voxel tokens; `decoder_language`:
then from each voxel token to the language tokens) -> transposed-conv
upsample, skip concat, 3D conv -> (`late_film`: FiLM on the same condition) -> 3D conv ->
translation logits (B, D, D, D) (`language_match`: plus each voxel's match with its best-matching
language token); spatial softmax + max-pool of the same features -> MLP ->
rotation (B, 3, bins), gripper (B, 2), collision (B, 2).

`use_language` / `use_skill` switch the inputs off for the ablations; switched-off inputs are
ignored, not required.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from einops import rearrange, repeat
from torch import nn

from model.config import ModelConfig
from model.targets import gaussian_heatmap
from model.voxel import CHANNELS

PROPRIO_DIM = 4  # gripper open, two finger joints, timestep (PerAct's low-dimensional state)
PROPRIO_TIMESTEP = 3  # the timestep's index in it (model.inputs.proprio_vector)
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


class LanguagePool(nn.Module):
    """Language tokens (B, 77, dim) + mask (B, 77) -> one summary (B, dim) for the FiLM condition.

    "mean": the masked mean. "attention": a learned query attends over the real tokens (one
    head per `heads`), so the summary can follow the word that picks the target.
    """

    def __init__(self, kind: str, dim: int, heads: int, dim_head: int):
        super().__init__()
        self.kind = kind
        if kind == "attention":
            self.query = nn.Parameter(torch.randn(1, 1, dim) * 0.02)
            self.attn = Attention(dim, dim, heads=heads, dim_head=dim_head)

    def forward(self, lang: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        if self.kind == "attention":
            query = repeat(self.query, "1 1 c -> b 1 c", b=lang.shape[0])
            return rearrange(self.attn(query, lang, mask=mask), "b 1 c -> b c")
        weights = rearrange(mask.to(lang.dtype), "b n -> b n 1")
        return (lang * weights).sum(dim=1) / weights.sum(dim=1).clamp(min=1.0)


def keyframe_timestep(scaled: torch.Tensor, max_timestep: int) -> torch.Tensor:
    """The keyframe timestep back from proprioception's [-1, 1] scalar (model.inputs.proprio_vector), as long."""
    return torch.round((scaled + 1.0) / 2.0 * (max_timestep - 1)).long().clamp(0, max_timestep - 1)


class LanguageMatch(nn.Module):
    """Voxel features (B, F, D, D, D) x language tokens (B, T, dim) + mask (B, T) -> (B, D, D, D):
    the soft maximum over the real tokens of a scaled dot product between each voxel's query and
    the token's key. The key projection is zero-initialised, so the match starts at the same
    constant everywhere (no effect on the heatmap's softmax) and is learned from there."""

    def __init__(self, voxel_dim: int, lang_dim: int, dim: int):
        super().__init__()
        self.scale = dim ** -0.5
        self.to_query = nn.Conv3d(voxel_dim, dim, kernel_size=1)
        self.to_key = nn.Linear(lang_dim, dim)
        nn.init.zeros_(self.to_key.weight)
        nn.init.zeros_(self.to_key.bias)

    def forward(self, voxels: torch.Tensor, lang: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        side = voxels.shape[-1]
        used = mask.any(dim=0)  # token positions that are padding in every sample add nothing
        lang, mask = lang[:, used], mask[:, used]
        query = rearrange(self.to_query(voxels), "b k x y z -> b (x y z) k")
        key = self.to_key(lang)  # (B, T, k)
        scores = torch.einsum("bnk,btk->bnt", query, key) * self.scale
        scores = scores.masked_fill(~mask[:, None, :], float("-inf"))
        match = torch.logsumexp(scores, dim=-1)  # (B, N)
        return rearrange(match, "b (x y z) -> b x y z", x=side, y=side, z=side)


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
        self.timestep_embedding = nn.Embedding(cfg.max_timestep, feat) if cfg.policy_timestep else None
        if self.timestep_embedding is not None:
            nn.init.zeros_(self.timestep_embedding.weight)
        self.pos_embedding = nn.Parameter(torch.randn(side ** 3, feat * 2) * 0.02)
        self.to_tokens = nn.Linear(feat * 2, dim)
        self.lang_proj = nn.Linear(cfg.language_dim, dim) if cfg.use_language else None
        # the "mean" pool has no parameters: configs without the switch load and initialise as before
        self.lang_pool = LanguagePool(cfg.language_pool, dim, cfg.heads, cfg.head_dim) if cfg.use_language else None
        self.skill_proj = nn.Linear(cfg.skill_embed_dim, dim) if cfg.use_skill else None

        self.latents = nn.Parameter(torch.randn(cfg.latents, dim) * 0.02)
        self.encoder_attn = Attention(dim, dim, heads=cfg.cross_heads, dim_head=cfg.head_dim, dropout=cfg.dropout)
        self.encoder_ff = FeedForward(dim, dropout=cfg.dropout)
        self.layers = nn.ModuleList([
            nn.ModuleList([Attention(dim, heads=cfg.heads, dim_head=cfg.head_dim, dropout=cfg.dropout),
                           FeedForward(dim, dropout=cfg.dropout)])
            for _ in range(cfg.self_attention_layers)])
        self.decoder_attn = Attention(dim, dim, heads=cfg.cross_heads, dim_head=cfg.head_dim, dropout=cfg.dropout)
        self.decoder_language = (Attention(dim, dim, heads=cfg.heads, dim_head=cfg.head_dim, dropout=cfg.dropout)
                                 if cfg.decoder_language and cfg.use_language else None)

        self.upsample = nn.Sequential(nn.ConvTranspose3d(dim, feat, kernel_size=patch, stride=patch), _act())
        self.final_conv = nn.Sequential(nn.Conv3d(feat * 2, feat, kernel_size=cfg.final_conv_kernel,
                                                  padding=cfg.final_conv_kernel // 2), _act())
        self.translation_conv = nn.Conv3d(feat, 1, kernel_size=3, padding=1)
        self.language_match = (LanguageMatch(feat, dim, cfg.language_match_dim)
                               if cfg.language_match and cfg.use_language else None)
        self.offset_conv = nn.Conv3d(feat, 3, kernel_size=1) if cfg.translation_offset else None
        if self.offset_conv is not None:  # starts at the voxel centre: a warm start acts as before
            nn.init.zeros_(self.offset_conv.weight)
            nn.init.zeros_(self.offset_conv.bias)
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
            condition.append(self.lang_pool(lang, lang_mask))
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
        if self.timestep_embedding is not None:
            low_dim = low_dim + self.timestep_embedding(keyframe_timestep(proprio[:, PROPRIO_TIMESTEP], cfg.max_timestep))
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
        if self.decoder_language is not None:
            decoded = decoded + self.decoder_language(decoded, lang, mask=lang_mask)

        grid = rearrange(decoded, "b (x y z) c -> b c x y z", x=side, y=side, z=side)
        upsampled = self.final_conv(torch.cat([self.upsample(grid), skip], dim=1))  # (B, F, D, D, D)
        upsampled = _apply_film(self.late_film, upsampled, condition)
        translation = rearrange(self.translation_conv(upsampled), "b 1 x y z -> b x y z")
        if self.language_match is not None:
            translation = translation + self.language_match(upsampled, lang, lang_mask)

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
        if self.offset_conv is not None:
            outputs["offset"] = 0.5 * torch.tanh(self.offset_conv(upsampled))  # (B, 3, D, D, D) in voxels
        if self.hover_head is not None:
            outputs["hover"] = self.hover_head(hidden)  # (B, heights + 1)
        return outputs


def offset_at(offset: torch.Tensor, flat: torch.Tensor) -> torch.Tensor:
    """The offset head's (B, 3, D, D, D) read at flat voxel indices (B,) or (B, K) -> (B, 3) or (B, K, 3)."""
    values = rearrange(offset, "b k x y z -> b (x y z) k")
    index = flat if flat.dim() == 2 else flat[:, None]
    picked = torch.gather(values, 1, repeat(index.long(), "b n -> b n k", k=3))
    return picked if flat.dim() == 2 else picked[:, 0]


def losses(outputs: dict[str, torch.Tensor], targets: dict[str, torch.Tensor],
           translation_sigma: float = 0.0) -> dict[str, torch.Tensor]:
    """Cross-entropy per head and their sum, equally weighted (PerAct).

    targets: "translation" (B,) flat voxel index x * D^2 + y * D + z (the (B, D, D, D) layout),
    "rotation" (B, 3) bin per Euler axis, "gripper" (B,), "collision" (B,) class indices.
    The rotation loss is the sum over the three axes, as PerAct's. With `translation_sigma` > 0
    the translation target is a Gaussian of that many voxels around the index instead of the
    one voxel (its cross-entropy then cannot fall below the target's entropy). With an "offset"
    output, targets["offset"] (B, 3) is where in the target voxel the position lies (in voxels,
    -0.5..0.5); its loss is the L1 distance of the offset read at the target voxel, summed over axes.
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
        "translation": F.cross_entropy(
            rearrange(outputs["translation"], "b x y z -> b (x y z)"),
            gaussian_heatmap(targets["translation"].long(), outputs["translation"].shape[1], translation_sigma)
            if translation_sigma > 0 else targets["translation"].long()),
        "rotation": sum(F.cross_entropy(outputs["rotation"][:, axis], targets["rotation"][:, axis].long())
                        for axis in range(3)),
        "gripper": F.cross_entropy(outputs["gripper"], targets["gripper"].long()),
        "collision": F.cross_entropy(outputs["collision"], targets["collision"].long()),
    }
    if "offset" in outputs:
        if targets.get("offset") is None or tuple(targets["offset"].shape) != (batch, 3):
            raise ValueError(f"target 'offset' must have shape {(batch, 3)} for a model with an offset head")
        predicted = offset_at(outputs["offset"], targets["translation"])
        result["offset"] = (predicted - targets["offset"]).abs().sum(dim=-1).mean()
    if "hover" in outputs:
        if targets.get("hover") is None or tuple(targets["hover"].shape) != (batch,):
            raise ValueError(f"target 'hover' must have shape {(batch,)} for a model with hover heights")
        result["hover"] = F.cross_entropy(outputs["hover"], targets["hover"].long())
    result["total"] = sum(result.values())
    return result
