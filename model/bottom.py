"""What every bottom level is: the one interface the network, the training loop, the agent and the
decoder see, whichever design sits behind it (model/policy.py PerAct's Perceiver over one voxel
grid; model/c2f.py coarse-to-fine voxel grids; model/views.py virtual orthographic views).

A bottom level is an `nn.Module` built from a `ModelConfig`:

- `forward(points (B, N, 3), colors (B, N, 3), proprio (B, 4), lang_tokens (B, T, C) | None,
  lang_mask (B, T) | None, skill (B, E) | None, focus (B, 3) | None)` -> outputs (logits):
  "translation" (B, D, D, D) the finest translation heatmap, on a grid whose cells are
  "translation_cell" (B, 3) metres from each sample's "translation_low" (B, 3) corner;
  "rotation" (B, 3, bins), "gripper" (B, 2), "collision" (B, 2); optionally "hover"; and the
  design's own (a coarse level, each view's heatmap, the grid or images it read). `focus`, the
  target position in training, is where a design that reads features at the chosen point (or
  zooms there) looks; None at inference, where it looks at its own choice.
- `loss(outputs, targets)` -> (losses, metrics): cross-entropies with "total" their sum, and
  "translation_accuracy" among the metrics. targets: "position" (B, 3) metres, "rotation" (B, 3)
  Euler bins, "gripper" (B,), "collision" (B,), optionally "hover" (B,).
- `snap(positions (B, 3))` -> (B, 3): each position at the design's action resolution (the centre
  of the finest cell that holds it): what an agent of the design can output at best.
"""

from __future__ import annotations

import torch
from torch import nn

from model.config import ModelConfig
from model.inputs import PROPRIO_DIM


class BottomLevel(nn.Module):
    """The base of every bottom level: its config and the check of its inputs (a wrong shape deep
    inside a network gives an unreadable error)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        cfg.validate()
        self.cfg = cfg

    def check_inputs(self, points, colors, proprio, lang_tokens, lang_mask, skill) -> int:
        cfg = self.cfg
        if not isinstance(points, torch.Tensor) or points.dim() != 3 or points.shape[-1] != 3:
            raise ValueError(
                f"points must be a (B, N, 3) tensor, got "
                f"{tuple(points.shape) if isinstance(points, torch.Tensor) else type(points).__name__}"
            )
        batch, count = points.shape[:2]
        _check("colors", colors, (batch, count, 3))
        _check("proprio", proprio, (batch, PROPRIO_DIM))
        if cfg.use_language:
            why = " (the config has use_language=True)"
            _check("lang_tokens", lang_tokens, (batch, cfg.language_tokens, cfg.language_dim), why)
            _check("lang_mask", lang_mask, (batch, cfg.language_tokens), why)
        if cfg.use_skill:
            _check("skill", skill, (batch, cfg.skill_embed_dim), " (the config has use_skill=True)")
        return batch

    def loss(self, outputs: dict, targets: dict) -> tuple[dict, dict]:
        raise NotImplementedError

    def snap(self, positions: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def action_resolution(self) -> float:
        """The edge of the finest cell an action can be placed in, metres (the largest over the axes):
        twice the farthest any of a fixed spread of positions in the bounds moves when snapped."""
        device = next(self.buffers(), torch.empty(0)).device
        low, high = torch.tensor(self.cfg.bounds[:3]), torch.tensor(self.cfg.bounds[3:])
        probe = (low + torch.rand(256, 3, generator=torch.Generator().manual_seed(0)) * (high - low)).to(
            device
        )
        return round(float((self.snap(probe) - probe).abs().max() * 2), 4)


def _check(name: str, tensor, shape: tuple, why: str = "") -> None:
    if tensor is None:
        raise ValueError(f"{name} is required{why} but was None")
    if not isinstance(tensor, torch.Tensor) or tuple(tensor.shape) != shape:
        got = tuple(tensor.shape) if isinstance(tensor, torch.Tensor) else type(tensor).__name__
        expected = "(" + ", ".join("B" if i == 0 else str(s) for i, s in enumerate(shape)) + ")"
        raise ValueError(f"{name} must have shape {expected} with B={shape[0]}, got {got}")


def target_positions(targets: dict, batch: int) -> torch.Tensor:
    """targets["position"] (B, 3) metres, checked."""
    position = targets.get("position")
    if position is None or tuple(position.shape) != (batch, 3):
        raise ValueError(
            f"target 'position' must have shape {(batch, 3)}, got "
            f"{None if position is None else tuple(position.shape)}"
        )
    return position.float()
