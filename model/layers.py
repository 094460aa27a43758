"""The layers every bottom level is built of, written once: attention, feed-forward, FiLM,
masked pooling, a Perceiver IO core, the conditioning on words and skill code, the action heads.

Shapes are named with einops; nothing here knows of voxels or views.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from einops import rearrange, repeat
from torch import nn

LEAKY_SLOPE = 0.02  # PerAct's LeakyReLU slope


def act() -> nn.Module:
    return nn.LeakyReLU(LEAKY_SLOPE)


class Attention(nn.Module):
    """Pre-norm multi-head attention: x (B, N, dim) attends over context (B, M, context_dim) -> (B, N, dim).

    Without a context it is self-attention. `mask` (B, M) bool marks the context entries that
    may be attended to (False = padding); (B, N, M) says it per query (a causal or block pattern).
    """

    def __init__(
        self,
        dim: int,
        context_dim: int | None = None,
        heads: int = 1,
        dim_head: int = 64,
        dropout: float = 0.0,
    ):
        super().__init__()
        inner = heads * dim_head
        self.heads, self.dropout = heads, dropout
        self.norm = nn.LayerNorm(dim)
        self.norm_context = nn.LayerNorm(context_dim) if context_dim is not None else None
        self.to_q = nn.Linear(dim, inner, bias=False)
        self.to_kv = nn.Linear(context_dim or dim, inner * 2, bias=False)
        self.to_out = nn.Linear(inner, dim)

    def forward(
        self, x: torch.Tensor, context: torch.Tensor | None = None, mask: torch.Tensor | None = None
    ) -> torch.Tensor:
        x = self.norm(x)
        context = x if context is None else self.norm_context(context)
        q = self.to_q(x)
        k, v = self.to_kv(context).chunk(2, dim=-1)
        q, k, v = (rearrange(t, "b n (h d) -> b h n d", h=self.heads) for t in (q, k, v))
        if mask is not None:
            mask = (
                rearrange(mask, "b m -> b 1 1 m") if mask.ndim == 2 else rearrange(mask, "b n m -> b 1 n m")
            )
        out = F.scaled_dot_product_attention(
            q, k, v, attn_mask=mask, dropout_p=self.dropout if self.training else 0.0
        )
        return self.to_out(rearrange(out, "b h n d -> b n (h d)"))


class FeedForward(nn.Module):
    """Pre-norm MLP (B, N, dim) -> (B, N, dim)."""

    def __init__(self, dim: int, mult: int = 4, dropout: float = 0.0):
        super().__init__()
        self.net = nn.Sequential(
            nn.LayerNorm(dim),
            nn.Linear(dim, dim * mult),
            nn.GELU(),
            nn.Dropout(dropout),
            nn.Linear(dim * mult, dim),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class PerceiverCore(nn.Module):
    """Perceiver IO: the tokens (B, N, dim) and a context (B, M, dim) with its mask are read into
    latents by cross-attention, mixed by self-attention, and read back out with the tokens as
    queries (no residual, as PerAct: the caller's skip features bring the local detail back).
    forward -> (decoded (B, N, dim), latents (B, L, dim))."""

    def __init__(
        self, dim: int, latents: int, layers: int, heads: int, head_dim: int, cross_heads: int, dropout: float
    ):
        super().__init__()
        self.latents = nn.Parameter(torch.randn(latents, dim) * 0.02)
        self.encoder_attn = Attention(dim, dim, heads=cross_heads, dim_head=head_dim, dropout=dropout)
        self.encoder_ff = FeedForward(dim, dropout=dropout)
        self.layers = nn.ModuleList(
            [
                nn.ModuleList(
                    [
                        Attention(dim, heads=heads, dim_head=head_dim, dropout=dropout),
                        FeedForward(dim, dropout=dropout),
                    ]
                )
                for _ in range(layers)
            ]
        )
        self.decoder_attn = Attention(dim, dim, heads=cross_heads, dim_head=head_dim, dropout=dropout)

    def forward(
        self,
        tokens: torch.Tensor,
        context: torch.Tensor | None = None,
        context_mask: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        batch = tokens.shape[0]
        sequence, mask = tokens, None
        if context is not None:
            sequence = torch.cat([tokens, context], dim=1)
            if context_mask is not None:  # the tokens are always real, so no query sees an empty context
                real = torch.ones(batch, tokens.shape[1], dtype=torch.bool, device=tokens.device)
                mask = torch.cat([real, context_mask], dim=1)
        latents = repeat(self.latents, "n c -> b n c", b=batch)
        latents = latents + self.encoder_attn(latents, sequence, mask=mask)
        latents = latents + self.encoder_ff(latents)
        for attn, ff in self.layers:
            latents = latents + attn(latents)
            latents = latents + ff(latents)
        return self.decoder_attn(tokens, latents), latents


def film_layer(condition_dim: int, channels: int) -> nn.Linear:
    """condition -> per-channel (scale, shift), zero-initialised: it starts as the identity, so
    conditioning is learned, not noise."""
    layer = nn.Linear(condition_dim, channels * 2)
    nn.init.zeros_(layer.weight)
    nn.init.zeros_(layer.bias)
    return layer


def apply_film(
    layer: nn.Linear | None, features: torch.Tensor, condition: torch.Tensor | None
) -> torch.Tensor:
    """features (B, C, ...) * (1 + scale) + shift over any spatial dimensions, or unchanged without a layer."""
    if layer is None:
        return features
    scale, shift = rearrange(layer(condition), "b (two c) -> two b c", two=2)
    spatial = (1,) * (features.dim() - 2)
    return features * (1 + scale.view(*scale.shape, *spatial)) + shift.view(*shift.shape, *spatial)


def mean_pool(tokens: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Tokens (B, T, dim) + mask (B, T) -> their masked mean (B, dim)."""
    weights = rearrange(mask.to(tokens.dtype), "b n -> b n 1")
    return (tokens * weights).sum(dim=1) / weights.sum(dim=1).clamp(min=1.0)


class Conditioning(nn.Module):
    """The instruction and the skill code as a bottom level takes them: context tokens (the words
    and the code, projected to the latent width) with their mask, and the FiLM condition vector
    ([mean-pooled projected words, skill embedding]). Switched-off inputs are ignored."""

    def __init__(self, language_dim: int, skill_dim: int, dim: int, use_language: bool, use_skill: bool):
        super().__init__()
        self.lang_proj = nn.Linear(language_dim, dim) if use_language else None
        self.skill_proj = nn.Linear(skill_dim, dim) if use_skill else None
        self.condition_dim = (dim if use_language else 0) + (skill_dim if use_skill else 0)

    def forward(
        self, lang_tokens: torch.Tensor | None, lang_mask: torch.Tensor | None, skill: torch.Tensor | None
    ) -> tuple[torch.Tensor | None, torch.Tensor | None, torch.Tensor | None]:
        tokens, masks, condition = [], [], []
        if self.lang_proj is not None:
            lang_mask = lang_mask.bool()
            lang = self.lang_proj(lang_tokens)
            condition.append(mean_pool(lang, lang_mask))
            tokens.append(lang)
            masks.append(lang_mask)
        if self.skill_proj is not None:
            condition.append(skill)
            tokens.append(rearrange(self.skill_proj(skill), "b c -> b 1 c"))
            masks.append(torch.ones(skill.shape[0], 1, dtype=torch.bool, device=skill.device))
        if not tokens:
            return None, None, None
        return torch.cat(tokens, dim=1), torch.cat(masks, dim=1), torch.cat(condition, dim=-1)


class ActionHeads(nn.Module):
    """Pooled features (B, in_dim) -> rotation (B, 3, bins), gripper (B, 2), collision (B, 2) logits
    (PerAct's MLP: in -> 4F -> F -> logits); with `hover_classes`, also "hover" (B, classes) from
    the same hidden features, a layer of its own (so a warm start keeps the MLP's weights)."""

    def __init__(self, in_dim: int, width: int, rotation_bins: int, hover_classes: int = 0):
        super().__init__()
        self.bins = rotation_bins
        self.net = nn.Sequential(
            nn.Linear(in_dim, width * 4),
            act(),
            nn.Linear(width * 4, width),
            act(),
            nn.Linear(width, rotation_bins * 3 + 4),
        )
        self.hover = nn.Linear(width, hover_classes) if hover_classes else None

    def forward(self, pooled: torch.Tensor) -> dict[str, torch.Tensor]:
        hidden = self.net[:-1](pooled)
        logits = self.net[-1](hidden)
        bins = self.bins * 3
        outputs = {
            "rotation": rearrange(logits[:, :bins], "b (r k) -> b r k", r=3),
            "gripper": logits[:, bins : bins + 2],
            "collision": logits[:, bins + 2 : bins + 4],
        }
        if self.hover is not None:
            outputs["hover"] = self.hover(hidden)
        return outputs

    @staticmethod
    def losses(outputs: dict[str, torch.Tensor], targets: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Cross-entropy per head (the rotation's summed over the three axes, as PerAct's): targets
        "rotation" (B, 3) bins, "gripper" (B,), "collision" (B,) classes, with a "hover" output "hover" (B,)."""
        batch = outputs["rotation"].shape[0]
        expected = {"rotation": (batch, 3), "gripper": (batch,), "collision": (batch,)}
        if "hover" in outputs:
            expected["hover"] = (batch,)
        for name, shape in expected.items():
            target = targets.get(name)
            if target is None or tuple(target.shape) != shape:
                got = None if target is None else tuple(target.shape)
                raise ValueError(f"target {name!r} must have shape {shape}, got {got}")
        result = {
            "rotation": sum(
                F.cross_entropy(outputs["rotation"][:, axis], targets["rotation"][:, axis].long())
                for axis in range(3)
            ),
            "gripper": F.cross_entropy(outputs["gripper"], targets["gripper"].long()),
            "collision": F.cross_entropy(outputs["collision"], targets["collision"].long()),
        }
        if "hover" in outputs:
            result["hover"] = F.cross_entropy(outputs["hover"], targets["hover"].long())
        return result
