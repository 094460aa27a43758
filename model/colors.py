"""Colour swaps: a demo with its nameable colours permuted, in the pixels and in the words alike.

With ten demos per task each colour word is seen in one or two of them (docs/lab/language.md, "Colour
swaps and layout partners"), too few to learn what it looks like. A demo of a
task whose instructions name colours records, per pixel, which of those colours is painted there
(sim/demo.py, `CAMERA_palette`), so a training sample can repaint the scene under a permutation of
the colours and say the permuted words. PyBullet's TinyRenderer shades a pixel as its paint times
one light intensity, the same for the three channels (checked on a demo of each of the five
tasks that name colours: under 0.003 off on every painted pixel), so repainting is the pixel's intensity times the new paint.
Black paint keeps no intensity: it is repainted at the median intensity of the image's other
painted pixels.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

DEFAULT_SHADE = 0.85  # TinyRenderer's intensities on the demos lie between 0.6 (shadow) and 0.94


@dataclass(frozen=True)
class ColorSwap:
    """One permutation of a demo's colours: `mapping` old name -> new name."""

    mapping: dict[str, str]
    old_rgb: np.ndarray  # (K, 3) the paint of palette index k + 1
    new_rgb: np.ndarray  # (K, 3) what it is repainted with

    def instruction(self, text: str) -> str:
        """The instruction with every colour word replaced at once (so a swap of two is a swap)."""
        names = sorted(self.mapping, key=len, reverse=True)
        pattern = re.compile(r"\b(" + "|".join(map(re.escape, names)) + r")\b")
        return pattern.sub(lambda match: self.mapping[match.group(1)], text)

    def repaint(self, rgb: np.ndarray, palette: np.ndarray) -> np.ndarray:
        """rgb (..., H, W, 3) uint8 and its palette indices (..., H, W) -> the repainted rgb."""
        hit = palette > 0
        out = rgb.copy()
        if not hit.any():
            return out
        index = palette[hit].astype(np.int64) - 1
        old, new = self.old_rgb[index], self.new_rgb[index]
        pixels = rgb[hit].astype(np.float32) / 255.0
        norm = (old * old).sum(axis=1)
        # the least-squares intensity: exact for TinyRenderer's shading, robust to a clipped channel
        shade = np.where(norm > 0, (pixels * old).sum(axis=1) / np.maximum(norm, 1e-9), np.nan)
        known = np.isfinite(shade)
        shade = np.where(known, shade, float(np.median(shade[known])) if known.any() else DEFAULT_SHADE)
        out[hit] = np.clip(np.rint(shade[:, None] * new * 255.0), 0, 255).astype(np.uint8)
        return out


def draw_swap(palette: dict, rng: np.random.Generator) -> ColorSwap:
    """A uniformly random permutation of a demo's `meta["palette"]` ({"names", "rgb"})."""
    names = list(palette["names"])
    rgb = np.asarray(palette["rgb"], dtype=np.float32).reshape(len(names), 3)
    order = rng.permutation(len(names))
    return ColorSwap(
        mapping={names[i]: names[j] for i, j in enumerate(order)}, old_rgb=rgb, new_rgb=rgb[order]
    )
