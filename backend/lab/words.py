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
one cabinet; the other of the two jars: `TaskEnv.reset`'s `layout_variation`), the scripted
expert's first target for it says how far the action *should* move: "expert move", beside the
agent's.

`expert_steps=K` probes a later decision instead: the scripted expert's first K waypoints are
executed (the agent acting on each observation before them, so its history is an episode's) and
the observation after them is probed, against the expert's next target. Why: the first target
is mostly an approach, a pose in free space above the object, which the agents here miss for
every word; with K=1 the probe asks about the grasp, where the object must be picked out.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np
from tqdm import tqdm

from backend.evaluation.attribution import attribute, kind_of
from model.agent import Agent
from sim.collect import EVAL_SEED_BASE
from sim.env import TaskEnv

MOVED_M = 0.01  # an action "moved" when its position changed by more than a centimetre (a third of a voxel)
PARTNER = "partner named"  # the instruction of a layout partner: another target of the same scene


def change_of(variant: dict) -> str:
    """The kind of change a variant is: 'position swapped', 'colour dropped', 'other word dropped',
    'partner named'."""
    if variant["change"] == PARTNER:
        return PARTNER
    kind = variant.get("kind") or kind_of(variant["word"])
    if variant["change"] == "dropped":
        return f"{kind or 'other word'} dropped"
    return f"{kind} swapped"


def follow_expert(env: TaskEnv, observation, steps: int, render: bool = True, on_observation=None):
    """From a fresh reset (`observation` its observation), execute the expert's first `steps`
    waypoints, calling `on_observation` with each observation before one is executed; the
    observation after them and the expert's next target."""
    waypoints = iter(env.expert())
    for done in range(steps + 1):
        waypoint = next(waypoints, None)
        if waypoint is None:
            raise ValueError(
                f"{env.name} seed {env.seed}: the expert has only {done} waypoints, "
                f"fewer than expert_steps + 1 = {steps + 1}"
            )
        if done == steps:
            return observation, np.asarray(waypoint.action.position, dtype=float)
        if on_observation is not None:
            on_observation(observation)
        result = env.step(waypoint.action, render=render)
        if result.failure is not None:
            raise ValueError(
                f"{env.name} seed {env.seed}: the expert's waypoint {done + 1} failed ({result.failure})"
            )
        observation = result.observation


def expert_targets(
    expert_env: TaskEnv, seed: int, variation: int, layout: dict, instructions: list[str], steps: int = 0
) -> dict:
    """For each instruction that is another variation's first phrasing *in the same scene*, the
    expert's target after `steps` waypoints for this variation and for that one; instructions
    without one are left out."""
    task_cls = expert_env.task_cls
    named = {task_cls.instructions(v)[0]: v for v in range(task_cls.variation_count()) if v != variation}
    wanted = {text: named[text] for text in instructions if text in named}
    if not wanted:
        return {}
    expert_env.reset(seed, variation, render=False)
    _, origin = follow_expert(expert_env, None, steps, render=False)
    targets = {}
    for text, other in wanted.items():
        if expert_env.reset_in_layout(seed, other, variation, layout):
            targets[text] = (origin, follow_expert(expert_env, None, steps, render=False)[1])
    return targets


def partner_variants(env: TaskEnv, seed: int, variation: int) -> list[dict]:
    """The first phrasing of the nearest layout partner (the other jar of the same two; the next
    drawer), as a variant: where the word swaps name something not in the scene (most colours for
    a jar), this one names the other target there is. Empty where the layout has no partner."""
    env.reset(seed, variation, render=False)
    partners = env.same_layout_variations(seed, limit=1)
    return [
        {
            "word": " ".join(map(str, env.task_cls.variation_words(other))),
            "change": PARTNER,
            "instruction": env.task_cls.instructions(other)[0],
        }
        for other in partners
    ]


def _against_expert(original: dict, changed: dict, targets: tuple[np.ndarray, np.ndarray] | None) -> dict:
    """How far the expert moves, and whether the changed action came nearer the changed instruction's
    target than the original action was (the word steered it that way; an agent blind to it never does)."""
    if targets is None:
        return {"expert_move_m": None, "toward_new_target": None}
    origin, target = targets
    before, after = (
        np.linalg.norm(np.asarray(a["position"], dtype=float) - target) for a in (original, changed)
    )
    return {
        "expert_move_m": float(np.linalg.norm(target - origin)),
        "toward_new_target": bool(after < before),
    }


def _summary(rows: list[dict]) -> dict:
    moves = np.asarray([row["translation_m"] for row in rows], dtype=float)
    known = [row for row in rows if row["expert_move_m"] is not None]
    return {
        "variants": len(rows),
        "layouts": len({row["seed"] for row in rows}),
        "code_changed": round(float(np.mean([row["code_changed"] for row in rows])), 3),
        "moved": round(float((moves > MOVED_M).mean()), 3),
        "mean_move_m": round(float(moves.mean()), 4),
        "max_move_m": round(float(moves.max()), 4),
        "expert_known": len(known),
        "expert_move_m": round(float(np.mean([r["expert_move_m"] for r in known])), 4) if known else None,
        "toward_new_target": round(float(np.mean([r["toward_new_target"] for r in known])), 3)
        if known
        else None,
        "mean_rotation_deg": round(float(np.mean([row["rotation_deg"] for row in rows])), 1),
        "gripper_flipped": round(float(np.mean([row["gripper_flip"] for row in rows])), 3),
    }


def grounding(
    checkpoint: str | Path,
    tasks: list[str],
    layouts: int,
    seed_base: int = EVAL_SEED_BASE,
    progress: bool = False,
    expert_steps: int = 0,
) -> dict:
    """Per task and kind of change, what the changed words do to the code and action, at the
    first observation or after the expert's first `expert_steps` waypoints."""
    if layouts < 1:
        raise ValueError(f"layouts must be at least 1, got {layouts}")
    if expert_steps < 0:
        raise ValueError(f"expert_steps must be at least 0, got {expert_steps}")
    agent = Agent.load(checkpoint)
    by_task: dict[str, dict[str, list[dict]]] = defaultdict(lambda: defaultdict(list))
    instructions: dict[str, set[str]] = defaultdict(set)
    with tqdm(total=len(tasks) * layouts, desc="words", disable=not progress) as bar:
        for task in tasks:
            size = agent.config.model.image_size
            with TaskEnv(task, image_size=size) as env, TaskEnv(task, image_size=size) as expert_env:
                for seed in range(seed_base, seed_base + layouts):
                    observation = env.reset(seed)
                    layout = env.layout()  # as reset: the expert's waypoints may move things
                    instruction = env.instructions[0]
                    instructions[task].add(instruction)
                    agent.reset()
                    observation, _ = follow_expert(
                        env,
                        observation,
                        expert_steps,
                        on_observation=lambda seen, said=instruction: agent.act(seen, said),
                    )
                    probe = attribute(
                        agent, observation, instruction, partner_variants(expert_env, seed, env.variation)
                    )
                    expert = expert_targets(
                        expert_env,
                        seed,
                        env.variation,
                        layout,
                        [v["instruction"] for v in probe["variants"] if v["change"] != "dropped"],
                        steps=expert_steps,
                    )
                    for variant in probe["variants"]:
                        against = _against_expert(
                            probe["action"], variant["action"], expert.get(variant["instruction"])
                        )
                        by_task[task][change_of(variant)].append({**variant, "seed": seed, **against})
                    bar.update()
    return {
        "checkpoint": str(checkpoint),
        "config": agent.config.name,
        "layouts": layouts,
        "expert_steps": expert_steps,
        "seeds": f"{seed_base}..{seed_base + layouts - 1}",
        "moved_threshold_m": MOVED_M,
        "tasks": {
            task: {
                "instructions": sorted(instructions[task]),
                "changes": {change: _summary(rows) for change, rows in sorted(by_task[task].items())},
            }
            for task in tasks
        },
    }


def to_markdown(report: dict) -> str:
    where = (
        "first observation"
        if not report["expert_steps"]
        else f"observation after the expert's first {report['expert_steps']} waypoint(s)"
    )
    lines = [
        f"`{report['checkpoint']}` ({report['config']}): each task's {where} on {report['layouts']} "
        f"{'held-out' if int(report['seeds'].split('..')[0]) >= EVAL_SEED_BASE else 'training-seed'} layouts "
        f"(seeds {report['seeds']}), its first phrasing, one word changed at a time (partner named: the "
        f"instruction of another target in the same scene, the other jar of the two). "
        f"Moved: the action's position changed by more than {100 * report['moved_threshold_m']:.0f} cm.",
        "Expert move: how far the scripted expert's target there moves for the changed instruction, where it "
        "names another variation of the same scene; toward: how often the agent's changed action came nearer "
        "that target than its original action was.",
        "",
        "| task | change | variants | code changed | action moved | mean move | max move | expert move |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for task, row in report["tasks"].items():
        for change, s in row["changes"].items():
            lines.append(
                f"| {task} | {change} | {s['variants']} | {s['code_changed']:.0%} | {s['moved']:.0%} | "
                f"{100 * s['mean_move_m']:.1f} cm | {100 * s['max_move_m']:.1f} cm | {_expert_cell(s)} |"
            )
    return "\n".join(lines)


def _expert_cell(summary: dict) -> str:
    if summary["expert_move_m"] is None:
        return "-"
    return (
        f"{100 * summary['expert_move_m']:.1f} cm ({summary['expert_known']} of {summary['variants']}); "
        f"agent toward it {summary['toward_new_target']:.0%}"
    )
