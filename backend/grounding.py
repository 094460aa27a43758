"""`experact words`: do the instruction's words reach the agent, over many layouts?

The attribution probe (backend/attribution.py) answers for one observation. This runs it on the
first observation of N held-out layouts per task (the evaluation's seeds, each layout's first
phrasing; `--first-seed 0` gives the training demos' layouts instead) and counts, per kind of
change (a word of a kind swapped for another of its kind, or a word dropped), how often the
skill code changes and how far the first action moves. A word that picks the target (the
drawer's position, the button's colour) should move the action by about the distance between
targets; a word an agent ignores moves nothing, and an agent without language moves nothing for
any word.

Where the changed instruction names another variation of the same scene (the three drawers of
one cabinet: the layout does not depend on the variation), the scripted expert's first target
for it says how far the action *should* move: "expert move", beside the agent's.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np
from tqdm import tqdm

from backend.attribution import attribute, kind_of
from model.agent import Agent
from sim.collect import EVAL_SEED_BASE
from sim.env import TaskEnv, same_layout

MOVED_M = 0.01  # an action "moved" when its position changed by more than a centimetre (a third of a voxel)


def change_of(variant: dict) -> str:
    """The kind of change a variant is: 'position swapped', 'colour dropped', 'other word dropped'."""
    kind = variant.get("kind") or kind_of(variant["word"])
    if variant["change"] == "dropped":
        return f"{kind or 'other word'} dropped"
    return f"{kind} swapped"


def _first_target(env: TaskEnv) -> np.ndarray:
    return np.asarray(next(iter(env.expert())).action.position, dtype=float)


def expert_targets(expert_env: TaskEnv, seed: int, variation: int, layout: dict, instructions: list[str]) -> dict:
    """For each instruction that is another variation's first phrasing *in the same scene*, the
    expert's first target for this variation and for that one; instructions without one are left out."""
    task_cls = expert_env.task_cls
    named = {task_cls.instructions(v)[0]: v for v in range(task_cls.variation_count()) if v != variation}
    wanted = {text: named[text] for text in instructions if text in named}
    if not wanted:
        return {}
    expert_env.reset(seed, variation, render=False)
    origin = _first_target(expert_env)
    targets = {}
    for text, other in wanted.items():
        expert_env.reset(seed, other, render=False)
        if same_layout(layout, expert_env.layout()):
            targets[text] = (origin, _first_target(expert_env))
    return targets


def _against_expert(original: dict, changed: dict, targets: tuple[np.ndarray, np.ndarray] | None) -> dict:
    """How far the expert moves, and whether the changed action came nearer the changed instruction's
    target than the original action was (the word steered it that way; an agent blind to it never does)."""
    if targets is None:
        return {"expert_move_m": None, "toward_new_target": None}
    origin, target = targets
    before, after = (np.linalg.norm(np.asarray(a["position"], dtype=float) - target) for a in (original, changed))
    return {"expert_move_m": float(np.linalg.norm(target - origin)), "toward_new_target": bool(after < before)}


def _summary(rows: list[dict]) -> dict:
    moves = np.asarray([row["translation_m"] for row in rows], dtype=float)
    known = [row for row in rows if row["expert_move_m"] is not None]
    return {"variants": len(rows), "layouts": len({row["seed"] for row in rows}),
            "code_changed": round(float(np.mean([row["code_changed"] for row in rows])), 3),
            "moved": round(float((moves > MOVED_M).mean()), 3),
            "mean_move_m": round(float(moves.mean()), 4), "max_move_m": round(float(moves.max()), 4),
            "expert_known": len(known),
            "expert_move_m": round(float(np.mean([r["expert_move_m"] for r in known])), 4) if known else None,
            "toward_new_target": round(float(np.mean([r["toward_new_target"] for r in known])), 3) if known else None,
            "mean_rotation_deg": round(float(np.mean([row["rotation_deg"] for row in rows])), 1),
            "gripper_flipped": round(float(np.mean([row["gripper_flip"] for row in rows])), 3)}


def grounding(checkpoint: str | Path, tasks: list[str], layouts: int, seed_base: int = EVAL_SEED_BASE,
              progress: bool = False) -> dict:
    """Per task and kind of change, what the changed words do to the first code and action."""
    if layouts < 1:
        raise ValueError(f"layouts must be at least 1, got {layouts}")
    agent = Agent.load(checkpoint)
    by_task: dict[str, dict[str, list[dict]]] = defaultdict(lambda: defaultdict(list))
    instructions: dict[str, set[str]] = defaultdict(set)
    with tqdm(total=len(tasks) * layouts, desc="words", disable=not progress) as bar:
        for task in tasks:
            size = agent.config.model.image_size
            with TaskEnv(task, image_size=size) as env, TaskEnv(task, image_size=size) as expert_env:
                for seed in range(seed_base, seed_base + layouts):
                    observation = env.reset(seed)
                    instruction = env.instructions[0]
                    instructions[task].add(instruction)
                    agent.reset()
                    probe = attribute(agent, observation, instruction)
                    expert = expert_targets(expert_env, seed, env.variation, env.layout(),
                                            [v["instruction"] for v in probe["variants"] if v["change"] != "dropped"])
                    for variant in probe["variants"]:
                        against = _against_expert(probe["action"], variant["action"], expert.get(variant["instruction"]))
                        by_task[task][change_of(variant)].append({**variant, "seed": seed, **against})
                    bar.update()
    return {
        "checkpoint": str(checkpoint), "config": agent.config.name, "layouts": layouts,
        "seeds": f"{seed_base}..{seed_base + layouts - 1}", "moved_threshold_m": MOVED_M,
        "tasks": {task: {"instructions": sorted(instructions[task]),
                         "changes": {change: _summary(rows) for change, rows in sorted(by_task[task].items())}}
                  for task in tasks},
    }


def to_markdown(report: dict) -> str:
    lines = [f"`{report['checkpoint']}` ({report['config']}): each task's first observation on {report['layouts']} "
             f"{'held-out' if int(report['seeds'].split('..')[0]) >= EVAL_SEED_BASE else 'training-seed'} layouts "
             f"(seeds {report['seeds']}), its first phrasing, one word changed at a time. "
             f"Moved: the first action's position changed by more than {100 * report['moved_threshold_m']:.0f} cm.",
             "Expert move: how far the scripted expert's first target moves for the changed instruction, where it "
             "names another variation of the same scene; toward: how often the agent's changed action came nearer "
             "that target than its original action was.",
             "", "| task | change | variants | code changed | action moved | mean move | max move | expert move |",
             "|---|---|---|---|---|---|---|---|"]
    for task, row in report["tasks"].items():
        for change, s in row["changes"].items():
            lines.append(f"| {task} | {change} | {s['variants']} | {s['code_changed']:.0%} | {s['moved']:.0%} | "
                         f"{100 * s['mean_move_m']:.1f} cm | {100 * s['max_move_m']:.1f} cm | {_expert_cell(s)} |")
    return "\n".join(lines)


def _expert_cell(summary: dict) -> str:
    if summary["expert_move_m"] is None:
        return "-"
    return (f"{100 * summary['expert_move_m']:.1f} cm ({summary['expert_known']} of {summary['variants']}); "
            f"agent toward it {summary['toward_new_target']:.0%}")
