"""`experact curves`: training runs side by side, from their metrics logs.

Loss against steps says which recipe learns more per sample; loss against wall-clock hours
says which learns more per hour on this machine, the budget that matters on 2 cores. Logged
losses are of one batch each, so the curves are rolling means over `window` log rows.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from model.runlog import METRICS, read_metrics

TAIL = 0.1  # the summary's final loss: the mean over the last tenth of the log


def load_metrics(run: str | Path) -> list[dict]:
    rows = read_metrics(Path(run) / METRICS)
    if not rows:
        raise ValueError(f"{Path(run) / METRICS} is empty: the run has not logged a step yet")
    return rows


def summarize(run: str | Path, rows: list[dict]) -> dict:
    """`rows`: the run's log as `load_metrics` reads it."""
    tail = rows[-max(1, int(len(rows) * TAIL)) :]
    last = rows[-1]
    return {
        "run": str(run),
        "steps": last["step"],
        "seconds": last["seconds"],
        "seconds_per_step": round(last["seconds"] / last["step"], 3),
        "final_loss": round(float(np.mean([r["loss"] for r in tail])), 3),
        "final_translation_loss": round(float(np.mean([r["loss_translation"] for r in tail])), 3),
        "tail_steps": [tail[0]["step"], last["step"]],
    }


def _smooth(values: list[float], window: int) -> np.ndarray:
    values = np.asarray(values, dtype=float)
    window = max(1, min(window, len(values)))
    kernel = np.ones(window) / window
    # 'valid' part only, so the start is not dragged towards zero
    return np.convolve(values, kernel, mode="valid")


def plot(logs: dict[str, list[dict]], path: str | Path, window: int = 20) -> Path:
    """`logs`: each run's label and its rows from `load_metrics`."""
    from backend.evaluation.figures import plt, save_figure  # matplotlib, Agg backend (no display)

    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for label, rows in logs.items():
        loss = _smooth([r["loss_translation"] for r in rows], window)
        cut = len(rows) - len(loss)  # each smoothed point sits at the end of its window
        axes[0].plot([r["step"] for r in rows][cut:], loss, label=label)
        axes[1].plot([r["seconds"] / 3600 for r in rows][cut:], loss, label=label)
    axes[0].set_xlabel("training step")
    axes[1].set_xlabel("training time (hours, this machine)")
    axes[0].set_ylabel(f"translation loss (nats, rolling mean of {window} logs)")
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].legend()
    fig.tight_layout()
    return save_figure(fig, path)
