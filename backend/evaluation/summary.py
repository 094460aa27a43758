"""An evaluation's summary: per-task success with Wilson intervals and failure reasons, the colours
seen in training and not, and the tables and chart `experact eval` writes."""

from __future__ import annotations

import csv
import io
import math
import os
from pathlib import Path

import numpy as np

from backend.evaluation.rollout import FAILURE_REASONS, AgentSpec, EpisodeResult
from sim.scene import MOTION_RULES
from sim.tasks import get_task

# An episode is "stuck" when the agent repeats its position (within a cpu voxel) this many times in a row.
STUCK_RADIUS_M, STUCK_REPEATS = 0.03, 3


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% confidence interval of a success rate (Wilson score; sound for small samples)."""
    if n == 0:
        return 0.0, 0.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def repeats_itself(result: EpisodeResult, radius: float = STUCK_RADIUS_M, times: int = STUCK_REPEATS) -> bool:
    """Did the agent answer `times` times in a row (after a first action) with a position within
    `radius` of its previous one? Such an agent keeps asking for the pose it is in, typically the
    end of the step it has just finished (`experact fit`'s "stays put"), until the episode runs out."""
    positions = np.asarray([a["position"] for a in result.actions], dtype=float).reshape(-1, 3)
    run = 0
    for step in np.linalg.norm(np.diff(positions, axis=0), axis=1):
        run = run + 1 if step < radius else 0
        if run >= times:
            return True
    return False


def _decoding_of(spec: AgentSpec, identity: dict | None) -> dict:
    """The decoding a checkpoint agent acted with: the spec's, else the checkpoint's own (its identity's)."""
    from model.decoding import Decoding

    return (spec.decoding or Decoding.from_dict((identity or {}).get("decoding"))).to_dict()


def task_table(results: list[EpisodeResult]) -> dict:
    """Per task, in the order first met: success, its Wilson interval, failure reasons, stuck
    episodes, and each episode's seed and outcome."""
    table = {}
    for task in dict.fromkeys(r.task for r in results):
        rows = [r for r in results if r.task == task]
        wins = sum(r.success for r in rows)
        low, high = wilson_interval(wins, len(rows))
        failures: dict[str, int] = {}
        for r in rows:
            if not r.success:
                failures[r.failure or "unknown"] = failures.get(r.failure or "unknown", 0) + 1
        table[task] = {
            "success": wins / len(rows),
            "episodes": len(rows),
            "ci95": [low, high],
            "failures": failures,
            "stuck": sum(not r.success and repeats_itself(r) for r in rows),
            "seeds": [r.seed for r in rows],
            # one character per episode, in the order of `seeds` (1: success): enough to pair two
            # evaluations episode by episode (`experact compare`) when the episode log is gone
            "outcomes": "".join("1" if r.success else "0" for r in rows),
        }
    return table


def summarize(results: list[EpisodeResult], spec: AgentSpec, identity: dict | None = None) -> dict:
    table = task_table(results)
    return {
        "agent": spec.label(),
        "agent_identity": identity or {},
        "interventions": spec.act_options(),
        **({"decoding": _decoding_of(spec, identity)} if spec.kind == "checkpoint" else {}),
        "tasks": table,
        "mean": float(np.mean([row["success"] for row in table.values()])) if table else 0.0,
        "episodes": len(results),
        "episode_rules": MOTION_RULES,  # how actions were executed (sim/scene.py): figures under other rules differ
        "collisions": spec.collisions,  # how the agent's collision flag was taken (COLLISION_RULES)
    }


def colour_split(results: list[EpisodeResult], demos: str | os.PathLike) -> dict:
    """For the tasks whose instructions name colours: success on episodes whose named colours all
    appear in that task's training demos (`seen_colours`) and on the others (`unseen_colours`)."""
    from sim.demo import DemoError, read_meta

    def colours(task: str, variation: int) -> set[str]:
        cls = get_task(task)  # a task's nameable colours are its `colors` (none: it names no colour)
        return {w for w in map(str, cls.variation_words(variation)) if w in cls.colors}

    seen: dict[str, set[str]] = {}
    for meta_dir in sorted(p for p in Path(demos).glob("*/*") if p.is_dir()):
        try:
            meta = read_meta(meta_dir)
        except DemoError:  # an unfinished write: not a training demo
            continue
        seen.setdefault(meta["task"], set()).update(colours(meta["task"], meta["variation"]))
    split: dict[str, dict] = {"seen_colours": {}, "unseen_colours": {}}
    for result in results:
        named = colours(result.task, result.variation)
        if not named:
            continue  # a task that names no colour
        kind = "seen_colours" if named <= seen.get(result.task, set()) else "unseen_colours"
        row = split[kind].setdefault(result.task, {"successes": 0, "episodes": 0})
        row["successes"] += int(result.success)
        row["episodes"] += 1
    for rows in split.values():
        for row in rows.values():
            row["success"] = row["successes"] / row["episodes"]
    return split


def to_markdown(summary: dict) -> str:
    lines = ["| task | success | 95% CI | episodes | failures | stuck |", "|---|---|---|---|---|---|"]
    for task, row in summary["tasks"].items():
        failures = ", ".join(f"{k} {v}" for k, v in sorted(row["failures"].items())) or "-"
        lines.append(
            f"| {task} | {row['success']:.0%} | {row['ci95'][0]:.0%}-{row['ci95'][1]:.0%} | "
            f"{row['episodes']} | {failures} | {row.get('stuck', '-')} |"
        )
    lines.append(
        f"| **mean** | **{summary['mean']:.1%}** | | {summary['episodes']} | | "
        f"{sum(row.get('stuck', 0) for row in summary['tasks'].values())} |"
    )
    lines.append("")
    lines.append(
        f"stuck: failed episodes in which the agent answered {STUCK_REPEATS} times in a row with a position "
        f"within {STUCK_RADIUS_M * 100:.0f} cm of its previous one (among the failures; they may end in any of them)."
    )
    return "\n".join(lines)


def to_csv(summary: dict) -> str:
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow(["task", "success", "ci95_low", "ci95_high", "episodes", *FAILURE_REASONS])
    for task, row in summary["tasks"].items():
        writer.writerow(
            [
                task,
                row["success"],
                *row["ci95"],
                row["episodes"],
                *[row["failures"].get(r, 0) for r in FAILURE_REASONS],
            ]
        )
    return buffer.getvalue()


def bar_chart(summary: dict, path: str | os.PathLike) -> Path:
    from backend.evaluation.figures import plt, save_figure  # matplotlib, Agg backend (no display)

    tasks = list(summary["tasks"])
    rates = [summary["tasks"][t]["success"] * 100 for t in tasks]
    low = [r - summary["tasks"][t]["ci95"][0] * 100 for r, t in zip(rates, tasks)]
    high = [summary["tasks"][t]["ci95"][1] * 100 - r for r, t in zip(rates, tasks)]
    fig, ax = plt.subplots(figsize=(9, 4))
    ax.bar(tasks, rates, yerr=[low, high], capsize=4, color="#4C72B0")
    ax.axhline(summary["mean"] * 100, color="#C44E52", linestyle="--", label=f"mean {summary['mean']:.0%}")
    ax.set_ylim(0, 100)
    ax.set_ylabel("success (%)")
    ax.set_title(f"closed-loop success: {Path(summary['agent']).name}")
    ax.legend()
    plt.setp(ax.get_xticklabels(), rotation=30, ha="right")
    fig.tight_layout()
    return save_figure(fig, path, dpi=120)
