"""Pictures of the skill log: word clouds per code (wordcloud) and count heatmaps (matplotlib);
`save_figure` writes any matplotlib figure to a file atomically."""

from __future__ import annotations

import io
import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # no display in a server
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from wordcloud import WordCloud  # noqa: E402


def _cloud(frequencies: dict[str, float], code: int) -> WordCloud:
    # A fixed random_state per code: the same counts always draw the same picture.
    cloud = WordCloud(width=480, height=320, background_color="white", random_state=code, prefer_horizontal=0.9,
                      max_words=60, colormap="viridis")
    return cloud.generate_from_frequencies(frequencies)


def wordcloud_png(frequencies: dict[str, float], code: int) -> bytes:
    buffer = io.BytesIO()
    _cloud(frequencies, code).to_image().save(buffer, format="PNG")
    return buffer.getvalue()


def wordcloud_svg(frequencies: dict[str, float], code: int) -> str:
    return _cloud(frequencies, code).to_svg(embed_font=False)


def heatmap_png(counts: np.ndarray, rows: list[str], columns: list[str], title: str, xlabel: str) -> bytes:
    """rows x columns counts, each row normalised to its share so rare words stay visible."""
    counts = np.asarray(counts, dtype=float).reshape(len(rows), len(columns))
    shares = counts / np.maximum(counts.sum(axis=1, keepdims=True), 1)
    height = max(2.5, 0.28 * len(rows) + 1.2)
    width = max(4.0, 0.45 * len(columns) + 2.5)
    fig, ax = plt.subplots(figsize=(width, height), dpi=100)
    image = ax.imshow(shares, aspect="auto", cmap="magma_r", vmin=0, vmax=1)
    ax.set_xticks(range(len(columns)), columns)
    ax.set_yticks(range(len(rows)), rows, fontsize=8)
    ax.set_xlabel(xlabel)
    ax.set_title(title)
    fig.colorbar(image, ax=ax, label="share of the row's uses")
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    plt.close(fig)
    return buffer.getvalue()


def save_figure(fig, path: str | os.PathLike, dpi: int = 110) -> Path:
    """Write `fig` as a PNG at `path` (folders made as needed) and close it; a reader never sees half a picture."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    fig.savefig(tmp, dpi=dpi, format="png")
    plt.close(fig)
    os.replace(tmp, path)
    return path
