"""Data-parallel training: two CPU processes under torchrun (gloo) through the real command line."""

import json
import subprocess
import sys
from pathlib import Path

from model.checkpoint import load_checkpoint
from sim.demo import record_demo, save_demo

BIN = Path(sys.executable).parent


def test_two_gloo_processes_train_and_rank_zero_checkpoints(tmp_path):
    data = tmp_path / "demos"
    save_demo(record_demo("meat_off_grill", 0, image_size=64, frame_every=20), data)
    out = tmp_path / "run"
    result = subprocess.run(
        [
            str(BIN / "torchrun"),
            "--standalone",
            "--nproc-per-node",
            "2",
            str(BIN / "experact"),
            "train",
            "--config",
            "tiny",
            "--data",
            str(data),
            "--out",
            str(out),
            "--steps",
            "6",
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    state = load_checkpoint(out / "checkpoint.pt")
    assert state["provenance"]["world_size"] == 2 and state["provenance"]["steps"] == 6
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert rows and rows[-1]["step"] == 6  # written once, by rank 0
    assert len(rows) == len({r["step"] for r in rows})
