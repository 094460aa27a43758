"""What identifies a checkpoint in a results file, and what a shipped checkpoint's card.json holds."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from sim.files import file_sha256


def checkpoint_identity(path: str | os.PathLike) -> dict:
    """What identifies a checkpoint in a results file: its hash, config, text encoder, training."""
    from model.checkpoint import decoding_of, load_checkpoint

    state = load_checkpoint(path)
    return {
        "path": str(path),
        "sha256": file_sha256(path),
        "config": state["config"]["name"],
        "bottom_level": state["config"]["model"].get("policy", "perceiver"),
        "decoding": decoding_of(state).to_dict(),
        "text_encoder": state["text_encoder"],
        "steps": state["provenance"]["steps"],
        "image_size": state["config"]["model"]["image_size"],
        "codebook_size": state["config"]["model"]["codebook_size"]
        if state["config"]["model"]["use_skill"]
        else 0,
    }


def model_card(
    checkpoint: str | os.PathLike,
    results: dict,
    metrics_path: str | os.PathLike | None = None,
    last: int = 200,
    decoding: dict | None = None,
) -> dict:
    """The facts a shipped checkpoint's card.json holds: training provenance, the text encoder,
    the file's hash, the evaluation (`results`: an `experact eval` results.json of this very
    checkpoint, measured with the decoding the card's agent acts with: `decoding`, else the
    checkpoint's own), and the end of the training log when `metrics_path` is given (else, for an
    exported copy whose card.json lies beside it, that card's). For an exported copy, `for_file`
    puts the copy's own hash and size in."""
    identity = checkpoint_identity(checkpoint)
    if results.get("agent_identity", {}).get("sha256") != identity["sha256"]:
        raise ValueError("the evaluation results are of another checkpoint (its sha256 differs)")
    from model.decoding import Decoding

    measured, acts = (
        Decoding.from_dict(decoding_in(results)),
        Decoding.from_dict(decoding or identity["decoding"]),
    )
    if measured != acts:
        raise ValueError(
            f"it was measured with {measured.label}, the export acts with {acts.label}: evaluate "
            "and export with the same --readout and --grasp-axis"
        )
    measured = measured.to_dict()
    from model.checkpoint import load_checkpoint

    provenance = load_checkpoint(checkpoint)["provenance"]
    card = {
        "config": identity["config"],
        "bottom_level": identity["bottom_level"],
        "training_steps": identity["steps"],
        "train_seconds": round(provenance["train_seconds"]),
        "data": {
            "demos": provenance["demos"],
            "tasks": provenance["tasks"],
            "transitions": provenance["transitions"],
        },
        "seed": provenance["seed"],
        "git_commit_at_training": provenance.get("git_commit"),
        **{key: provenance[key] for key in ("extended_from", "init_from") if key in provenance},
        "text_encoder": identity["text_encoder"],
        "sha256": identity["sha256"],
        "size_bytes": Path(checkpoint).stat().st_size,
        "evaluation": {
            "episodes": results["episodes"],
            "mean": results["mean"],
            "max_steps": results["max_steps"],
            "multi_language": results["multi_language"],
            "wall_seconds": results["wall_seconds"],
            "decoding": measured,
            "collisions": results.get("collisions", "predicted"),
            "per_task": {
                task: {
                    "success": row["success"],
                    "episodes": row["episodes"],
                    "failures": row["failures"],
                    "seeds": f"{min(row['seeds'])}..{max(row['seeds'])}",
                }
                for task, row in results["tasks"].items()
            },
        },
    }
    if metrics_path is not None and Path(metrics_path).is_file():
        from model.runlog import read_metrics

        rows = read_metrics(metrics_path)
        tail = [row for row in rows if row["step"] > identity["steps"] - last]
        if tail:
            card[f"final_training_loss_mean_last_{last}_steps"] = round(
                float(np.mean([r["loss"] for r in tail])), 3
            )
            if "codebook_usage" in tail[0]:
                card[f"codebook_usage_last_{last}_steps"] = round(
                    float(np.mean([r["codebook_usage"] for r in tail])), 1
                )
    elif (beside := Path(checkpoint).parent / "card.json").is_file():
        # a shipped copy exported again (another readout): its own card kept the training log's end
        earlier = json.loads(beside.read_text())
        if isinstance(earlier, dict) and earlier.get("sha256") == identity["sha256"]:
            card.update(
                {
                    key: value
                    for key, value in earlier.items()
                    if key.startswith(("final_training_loss_mean_last_", "codebook_usage_last_"))
                }
            )
    return card


def decoding_in(summary: dict) -> dict:
    """The decoding an evaluation summary was measured with (summaries written before it was one
    value kept "readout", "grasp_axis" and "no_op_radius" at the top)."""
    if "decoding" in summary:
        return summary["decoding"]
    from model.decoding import Decoding

    return Decoding.from_dict(summary).to_dict()  # from_dict reads just those keys, PerAct's where missing


def for_file(card: dict, path: str | os.PathLike) -> dict:
    """The card of an exported copy of its checkpoint (same weights, another file)."""
    return {**card, "sha256": file_sha256(path), "size_bytes": Path(path).stat().st_size}
