"""`experact replay`: what a logged episode did in the scene, step by step.

An episode log (`experact eval`'s episodes.jsonl) keeps the agent's actions, not the scene. The
simulator is deterministic, so the scene is rebuilt: reset the task to the episode's seed and
variation, step the logged actions again (no cameras: only physics), and read after each what the
simulator knows and the log does not: which named body (and link) the gripper holds, and which
body the action's position was nearest in the scene it was taken in. The replay's outcome is
compared with the logged one, so a replay that drifted from the episode says so.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np

from sim.actions import Action, InvalidActionError
from sim.env import TaskEnv
from sim.tasks import TASK_NAMES

REQUIRED = ("task", "seed", "variation", "actions")


def load_episodes(path: str | Path) -> list[dict]:
    """The rows of an episode log (JSON lines), each checked for what a replay needs."""
    path = Path(path)
    if path.is_dir():
        path = path / "episodes.jsonl"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such episode log (experact eval writes episodes.jsonl)")
    rows = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}:{number}: not JSON ({exc.msg})") from None
        missing = [key for key in REQUIRED if key not in row] if isinstance(row, dict) else list(REQUIRED)
        if missing:
            raise ValueError(f"{path}:{number}: an episode needs {', '.join(missing)}")
        if row["task"] not in TASK_NAMES:
            raise ValueError(f"{path}:{number}: unknown task {row['task']!r}")
        try:
            row["actions"] = [Action.from_dict(action) for action in row["actions"]]
        except (InvalidActionError, KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{path}:{number}: a malformed action ({exc})") from None
        rows.append(row)
    if not rows:
        raise ValueError(f"{path}: no episodes")
    return rows


def replay_episode(env: TaskEnv, row: dict) -> dict:
    """Step one logged episode again; per step the action, what it went to and what is held after."""
    env.reset(int(row["seed"]), int(row["variation"]), render=False)
    steps = []
    for index, action in enumerate(row["actions"]):
        near, distance = env.nearest_part(np.asarray(action.position))
        result = env.step(action, render=False)
        grasp = env.scene.grasp
        steps.append(
            {
                "step": index,
                "gripper_open": action.gripper_open,
                "position": list(action.position),
                "nearest": near,
                "nearest_m": round(distance, 4),
                "held": env.part_name(grasp.body, grasp.link) if grasp is not None else None,
                "success": bool(result.success),
                "failure": result.failure.value if result.failure else None,
            }
        )
        if result.done:
            break
    replayed = bool(steps and steps[-1]["success"])
    logged = row.get("success")
    return {
        "task": row["task"],
        "seed": int(row["seed"]),
        "variation": int(row["variation"]),
        "instruction": row.get("instruction"),
        "logged_success": logged,
        "replayed_success": replayed,
        "reproduced": None if logged is None else bool(logged) == replayed,
        "first_held": next((s["held"] for s in steps if s["held"]), None),
        "steps": steps,
    }


def replay(rows: list[dict], progress=None) -> list[dict]:
    """Replay every row, one simulator per task (`progress`: a tqdm-like wrapper, or None)."""
    out = []
    for task in dict.fromkeys(row["task"] for row in rows):
        mine = [row for row in rows if row["task"] == task]
        with TaskEnv(task) as env:
            for row in progress(mine, desc=task) if progress else mine:
                out.append(replay_episode(env, row))
    return out


def summary(episodes: list[dict]) -> dict:
    """Per task: episodes, how many the replay reproduced, successes, and the first body held."""
    tasks = {}
    for episode in episodes:
        entry = tasks.setdefault(
            episode["task"], {"episodes": 0, "reproduced": 0, "successes": 0, "first_held": Counter()}
        )
        entry["episodes"] += 1
        entry["reproduced"] += bool(episode["reproduced"])
        entry["successes"] += episode["replayed_success"]
        entry["first_held"][episode["first_held"] or "nothing"] += 1
    return {
        task: {**entry, "first_held": dict(entry["first_held"].most_common())}
        for task, entry in tasks.items()
    }


def to_markdown(episodes: list[dict], show_steps: bool = True) -> str:
    lines = [
        "| task | episodes | replay reproduces the log | successes | first body held |",
        "|---|---|---|---|---|",
    ]
    for task, entry in summary(episodes).items():
        held = ", ".join(f"{name} {count}" for name, count in entry["first_held"].items())
        lines.append(
            f"| {task} | {entry['episodes']} | {entry['reproduced']} | {entry['successes']} | {held} |"
        )
    if show_steps:
        for episode in episodes:
            outcome = (
                "success"
                if episode["replayed_success"]
                else (episode["steps"][-1]["failure"] or "no success")
            )
            drift = (
                ""
                if episode["reproduced"] in (True, None)
                else " (the log says otherwise: the replay drifted)"
            )
            lines += [
                "",
                f"{episode['task']} seed {episode['seed']} variation {episode['variation']}: "
                f'"{episode["instruction"]}", {outcome}{drift}',
                "",
                "| step | gripper | position (m) | nearest body (m) | held after |",
                "|---|---|---|---|---|",
            ]
            for step in episode["steps"]:
                x, y, z = step["position"]
                lines.append(
                    f"| {step['step']} | {'open' if step['gripper_open'] else 'close'} | "
                    f"{x:.3f}, {y:.3f}, {z:.3f} | {step['nearest']} ({step['nearest_m']:.3f}) | "
                    f"{step['held'] or '-'} |"
                )
    return "\n".join(lines)
