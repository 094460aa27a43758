"""A training run's metrics log (`metrics.jsonl` in the run folder, one JSON object per logged
step), written by model/train.py and read by `experact curves` and the model card. Kept apart
from the training loop so that reading a log does not import torch."""

from __future__ import annotations

import json
import os
from pathlib import Path

METRICS = "metrics.jsonl"


def read_metrics(path: str | os.PathLike) -> list[dict]:
    """A run's metrics log, in step order. A resumed run appends, so it may repeat steps it had
    logged before the kill: the last of each is kept."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: a run folder written by `experact train`")
    rows = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            raise ValueError(f"{path} line {number} is not JSON") from None
    by_step = {row["step"]: row for row in rows}
    return [by_step[step] for step in sorted(by_step)]
