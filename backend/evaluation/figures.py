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

from sim.files import atomic_file  # noqa: E402


def _cloud(frequencies: dict[str, float], code: int) -> WordCloud:
    # A fixed random_state per code: the same counts always draw the same picture.
    cloud = WordCloud(
        width=480,
        height=320,
        background_color="white",
        random_state=code,
        prefer_horizontal=0.9,
        max_words=60,
        colormap="viridis",
    )
    return cloud.generate_from_frequencies(frequencies)


def wordcloud_png(frequencies: dict[str, float], code: int) -> bytes:
    buffer = io.BytesIO()
    _cloud(frequencies, code).to_image().save(buffer, format="PNG")
    return buffer.getvalue()


def wordcloud_svg(frequencies: dict[str, float], code: int) -> str:
    return _cloud(frequencies, code).to_svg(embed_font=False)


def cluster_order(table) -> tuple[list[int], list[int]]:
    """Orders of a table's rows and of its columns that put alike ones side by side: average-linkage
    clustering of their share profiles (cosine distance), read off in leaf order."""
    from scipy.cluster.hierarchy import leaves_list, linkage

    def order(matrix: np.ndarray) -> list[int]:
        if len(matrix) < 3:
            return list(range(len(matrix)))
        profiles = matrix / np.maximum(matrix.sum(axis=1, keepdims=True), 1) + 1e-9  # an empty row: defined
        return [int(i) for i in leaves_list(linkage(profiles, method="average", metric="cosine"))]

    table = np.asarray(table, dtype=float)
    return order(table), order(table.T)


def heatmap_png(counts: np.ndarray, rows: list[str], columns: list[str], title: str, xlabel: str) -> bytes:
    """rows x columns counts, each row normalised to its share so rare words stay visible; the colour
    scale runs to the largest share there is."""
    counts = np.asarray(counts, dtype=float).reshape(len(rows), len(columns))
    shares = counts / np.maximum(counts.sum(axis=1, keepdims=True), 1)
    height = max(2.5, 0.32 * len(rows) + 1.4)
    width = max(4.0, 0.5 * len(columns) + 2.8)
    fig, ax = plt.subplots(figsize=(width, height), dpi=100)
    image = ax.imshow(shares, aspect="auto", cmap="magma_r", vmin=0, vmax=max(float(shares.max()), 1e-9))
    ax.set_xticks(range(len(columns)), columns, fontsize=10)
    ax.set_yticks(range(len(rows)), rows, fontsize=10)
    ax.set_xlabel(xlabel)
    ax.set_title(title)
    fig.colorbar(image, ax=ax, label="share of the row's uses")
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    plt.close(fig)
    return buffer.getvalue()


def project_2d(vectors) -> np.ndarray:
    """(K, D) vectors -> (K, 2): their first two principal components (centred; SVD)."""
    vectors = np.asarray(vectors, dtype=float)
    centred = vectors - vectors.mean(axis=0, keepdims=True)
    if len(vectors) < 2 or not np.any(centred):
        return np.zeros((len(vectors), 2))
    _, _, axes = np.linalg.svd(centred, full_matrices=False)
    points = centred @ axes[:2].T
    return np.pad(points, ((0, 0), (0, 2 - points.shape[1])))


def codebook_png(points: np.ndarray, uses: list[int], labels: list[str]) -> bytes:
    """The codebook as a picture: each code at its 2D point, sized by its uses (unused codes hollow),
    labelled with its number and most specific words."""
    fig, ax = plt.subplots(figsize=(7.5, 5.5), dpi=100)
    top = max(max(uses), 1)
    for k, ((x, y), n, label) in enumerate(zip(points, uses, labels)):
        size = 40 + 900 * n / top
        ax.scatter([x], [y], s=size, facecolors="#5b3fa0" if n else "none", edgecolors="#3b1f6b", alpha=0.75)
        ax.annotate(
            f"{k}: {label}" if label else str(k),
            (x, y),
            xytext=(6, 6),
            textcoords="offset points",
            fontsize=9,
        )
    ax.set_xlabel("first principal component of the code vectors")
    ax.set_ylabel("second")
    ax.set_title("the codebook: codes near each other have near vectors; size = uses")
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    plt.close(fig)
    return buffer.getvalue()


def save_figure(fig, path: str | os.PathLike, dpi: int = 110) -> Path:
    """Write `fig` as a PNG at `path` (folders made as needed) and close it; a reader never sees half a picture."""
    try:
        with atomic_file(path) as tmp:
            fig.savefig(tmp, dpi=dpi, format="png")
    finally:
        plt.close(fig)
    return Path(path)
