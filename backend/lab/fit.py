"""`experact fit`: how well a checkpoint fits demos, usually the ones it was trained on.

The question to ask before blaming generalisation: if an agent misses its targets on its own
training transitions, it underfits, and more data or augmentation will not help; a cheaper
step (more samples per hour), a better learning rate or a bigger model might. Every keyframe
transition of the demos, eval mode, no augmentation, each demo's first phrasing: the loss per
head and the translation error (the most likely voxel's centre against the target), overall and
per task; and the position error, from the position the agent would act on (decoded as the agent
decodes it, model/decoding.py: readout, priors, hover height) to the demo's own, overall, per task
and per expert phase of the target keyframe.
Beside each phase, the error of a guess that ignores the scene: the mean target of that task and
phase over the other demos. An agent no better than it is not finding the object it is told of.
And how often it stays put: of the transitions whose target is more than 5 cm from the gripper,
the share it answers with a position within 3 cm of where the gripper already is. In closed loop
such an agent repeats the step it has just finished until the episode runs out (an earlier agent did so
on every carry of close_jar and light_bulb_in: the observation at the end of a lift looks like the
in-between steps of that lift, whose target is where the gripper now is; docs/lab/tasks.md).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from model.agent import Agent
from model.dataset import DemoDataset
from model.decoding import Decoding
from model.train import evaluate

WITHIN_M = (0.02, 0.05)
MOVES_M = 0.05  # a target farther than this from the gripper asks it to move...
STAYS_M = 0.03  # ...and an answer within this of the gripper (about a cpu voxel) stays put


def _errors(errors: list[float]) -> dict:
    values = np.asarray(errors, dtype=float)
    return {
        "transitions": int(values.size),
        "median_m": round(float(np.median(values)), 4),
        **{f"within_{int(limit * 100)}cm": round(float((values < limit).mean()), 3) for limit in WITHIN_M},
    }


def fit(
    checkpoint: str | Path, data: str | Path, tasks: list[str] | None = None, decoding: Decoding | None = None
) -> dict:
    agent = Agent.load(checkpoint, decoding=decoding)  # None: the checkpoint's own
    dataset = DemoDataset(data, tasks=tasks, demo_augmentation=False)
    dataset.require_image_size(agent.config)
    config = replace(agent.config, train=replace(agent.config.train, multi_language=False))
    result = evaluate(agent.net, dataset, config, agent.encoder, decoding=agent.decoding)
    by_task: dict[str, list[float]] = {}
    positions: dict[str, list[float]] = {}
    # and per expert phase of the target keyframe (approach, grasp, pull...): which step it misses
    by_phase: dict[str, dict[str, list[float]]] = {}
    targets: dict[tuple[str, str], list[tuple[int, np.ndarray]]] = {}  # (task, phase) -> (demo, position)
    stays: dict[
        tuple[str, str], list[bool]
    ] = {}  # (task, phase) -> stayed put, for targets away from the gripper
    for transition, error, position_error, predicted in zip(
        dataset.transitions,
        result["translation_error"],
        result["position_error"],
        result["predicted_position"],
    ):
        demo = dataset.demos[transition.demo]
        phase = demo.steps[transition.target]["phase"]
        by_task.setdefault(demo.task, []).append(error)
        positions.setdefault(demo.task, []).append(position_error)
        # the action's position against the demo's own target: for a model with hover heights the
        # heatmap's target (translation_error) is the keyframe below a hover, not the hover itself
        by_phase.setdefault(demo.task, {}).setdefault(phase, []).append(position_error)
        target = np.asarray(demo.keyframe_action(transition.target).position, dtype=float)
        targets.setdefault((demo.task, phase), []).append((transition.demo, target))
        gripper = np.asarray(demo.steps[transition.step]["gripper_pose"][:3], dtype=float)
        stays.setdefault((demo.task, phase), [])
        if np.linalg.norm(target - gripper) > MOVES_M:
            stays[demo.task, phase].append(bool(np.linalg.norm(np.asarray(predicted) - gripper) < STAYS_M))
    return {
        "checkpoint": str(checkpoint),
        "config": agent.config.name,
        "data": str(data),
        "demos": len(dataset.demos),
        "decoding": agent.decoding.to_dict(),
        "loss": {key: round(value, 3) for key, value in result["loss"].items()},
        "translation_error": _errors(result["translation_error"]),
        "position_error": _errors(result["position_error"]),
        "tasks": {
            task: {
                **_errors(errors),
                "position_error": _errors(positions[task]),
                "phases": {
                    phase: {
                        **_errors(values),
                        "guess_median_m": _mean_guess(targets[task, phase]),
                        **_stays(stays[task, phase]),
                    }
                    for phase, values in by_phase[task].items()
                },
            }
            for task, errors in sorted(by_task.items())
        },
    }


def _stays(stayed: list[bool]) -> dict:
    """Of the transitions asking the gripper to move ("moves"), the share answered in place."""
    return {
        "moves": len(stayed),
        "stayed": int(sum(stayed)),
        "stays_put": round(float(np.mean(stayed)), 3) if stayed else None,
    }


def _mean_guess(targets: list[tuple[int, np.ndarray]]) -> float | None:
    """Median error of guessing each target as the mean of the other demos' (None with one demo)."""
    errors = [
        float(np.linalg.norm(np.mean([p for d, p in targets if d != demo], axis=0) - position))
        for demo, position in targets
        if any(d != demo for d, _ in targets)
    ]
    return round(float(np.median(errors)), 4) if errors else None


def to_markdown(report: dict) -> str:
    loss, overall = report["loss"], report["translation_error"]
    lines = [
        f"`{report['checkpoint']}` ({report['config']}) on {report['demos']} demos under `{report['data']}`, "
        f"{overall['transitions']} keyframe transitions, no augmentation:",
        "",
        "loss: " + ", ".join(f"{key} {value:.3f}" for key, value in loss.items()),
        "",
        "| task | transitions | median translation error | within 2 cm | within 5 cm |",
        "|---|---|---|---|---|",
    ]
    for task, row in [*report["tasks"].items(), ("**all**", overall)]:
        lines.append(_row(task, row))
    decoding = Decoding.from_dict(report["decoding"])
    lines += [
        "",
        f"Position error (the position it would act on, decoded as the agent does: {decoding.label}, "
        "against the demo's own):",
        "",
        "| task | transitions | median position error | within 2 cm | within 5 cm |",
        "|---|---|---|---|---|",
    ]
    for task, row in [
        *((t, r["position_error"]) for t, r in report["tasks"].items()),
        ("**all**", report["position_error"]),
    ]:
        lines.append(_row(task, row))
    lines += [
        "",
        "Per phase of the target keyframe (the expert's plan; the mean-target guess ignores the scene: "
        "each target guessed as the mean of the other demos' for that task and phase; stays put: of the "
        f"transitions whose target is over {MOVES_M * 100:.0f} cm from the gripper, those answered within "
        f"{STAYS_M * 100:.0f} cm of it):",
        "",
        "| task | phase | transitions | median position error | within 2 cm | within 5 cm | mean-target guess "
        "| stays put |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for task, row in report["tasks"].items():
        lines.extend(
            f"{_row(f'{task} | {phase}', values)} {_cm(values['guess_median_m'])} | {_stayed(values)} |"
            for phase, values in row["phases"].items()
        )
    return "\n".join(lines)


def _stayed(values: dict) -> str:
    if not values["moves"]:
        return "-"
    return f"{values['stayed']} of {values['moves']}"


def _cm(metres: float | None) -> str:
    return "-" if metres is None else f"{100 * metres:.1f} cm"


def _row(label: str, row: dict) -> str:
    return (
        f"| {label} | {row['transitions']} | {100 * row['median_m']:.1f} cm | {row['within_2cm']:.0%} | "
        f"{row['within_5cm']:.0%} |"
    )
