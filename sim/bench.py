"""The simulator benchmark: expert success per task, camera render time, demo collection time."""

from __future__ import annotations

import tempfile
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np
from tqdm import tqdm

from sim.collect import EVAL_SEED_BASE, collect
from sim.env import TaskEnv
from sim.keyframes import discover_keyframes

# The mean keyframes of RLBench's demos as PerAct's heuristic finds them (PerAct, Table 3): what
# our experts' waypoints are matched against.
RLBENCH_KEYFRAMES = {
    "open_drawer": 3.0,
    "meat_off_grill": 5.0,
    "slide_block_to_color_target": 4.7,
    "turn_tap": 2.0,
    "close_jar": 6.0,
    "stack_blocks": 14.6,
    "light_bulb_in": 7.0,
    "push_buttons": 3.8,
}


def expert_episode(task: str, seed: int, variation: int | None = None) -> dict:
    """Run the expert once without rendering: solved (and why not), its keyframes as PerAct's
    heuristic finds them in the recorded steps, the actions it took until the success check first
    held (what an agent must get right: episodes end on success), and how each motion was found."""
    with TaskEnv(task) as env:
        env.reset(seed, variation, render=False)
        steps: list[dict] = []
        env.scene.recorder = lambda: steps.append(
            {"open": env.scene.gripper_open, "velocity": env.scene.robot.arm_qd().tolist()}
        )
        env.scene.record()
        why = "success check true at reset" if env.success() else None
        actions, until_success = 0, None
        if why is None:
            for waypoint in env.expert():
                result = env.step(waypoint.action, render=False)
                actions += 1
                if result.failure is not None:
                    why = f"{waypoint.phase}: {result.failure.value}"
                    break
                if result.success and until_success is None:
                    until_success = actions
        env.scene.recorder = None
        if why is None:
            env.scene.settle(env.task.settle_seconds)
            why = None if env.success() else "success check false after the expert"
        keyframes = discover_keyframes([float(s["open"]) for s in steps], [s["velocity"] for s in steps])
        motions = env.scene.motions
        return {
            "seed": seed,
            "variation": env.variation,
            "solved": why is None,
            "why": why,
            "keyframes": len(keyframes),
            "until_success": until_success or actions,
            "planned": sum(m.planned for m in motions),
            "motions": len(motions),
            "plan_ms": [m.plan_ms for m in motions],
        }


def expert_success(tasks: list[str], seeds: int, workers: int, progress: bool = True) -> dict[str, dict]:
    """Expert success over `seeds` held-out seeds per task (no retries, unlike collection), with
    its keyframe counts (mean and most) and how its motions were found (planning time p50/p95,
    the share of motions that needed a plan)."""
    jobs = [(task, EVAL_SEED_BASE + i) for task in tasks for i in range(seeds)]
    outcomes: dict[str, list] = {task: [] for task in tasks}
    with ProcessPoolExecutor(max_workers=max(1, workers)) as pool:
        results = pool.map(expert_episode, [j[0] for j in jobs], [j[1] for j in jobs])
        for (task, _), row in tqdm(zip(jobs, results), total=len(jobs), desc="expert", disable=not progress):
            outcomes[task].append(row)
    return {
        task: {**summarize_episodes(rows), "rlbench_keyframes": RLBENCH_KEYFRAMES.get(task)}
        for task, rows in outcomes.items()
    }


def summarize_episodes(rows: list[dict]) -> dict:
    keyframes = [r["keyframes"] for r in rows]
    plan_ms = [ms for r in rows for ms in r["plan_ms"]]
    motions = sum(r["motions"] for r in rows)
    return {
        "expert_success": sum(r["solved"] for r in rows) / len(rows),
        "mean_keyframes": round(float(np.mean(keyframes)), 2),
        "max_keyframes": int(max(keyframes)),
        "mean_until_success": round(float(np.mean([r["until_success"] for r in rows])), 2),
        "plan_ms_p50": round(float(np.percentile(plan_ms, 50)), 1) if plan_ms else None,
        "plan_ms_p95": round(float(np.percentile(plan_ms, 95)), 1) if plan_ms else None,
        "planned_share": round(sum(r["planned"] for r in rows) / motions, 4) if motions else 0.0,
        "failures": [{"seed": r["seed"], "reason": r["why"]} for r in rows if not r["solved"]],
    }


def render_ms(task: str = "meat_off_grill", repeats: int = 10, image_size: int = 128) -> float:
    """Median wall time to render the four cameras once."""
    with TaskEnv(task, image_size=image_size) as env:
        env.reset(0, render=False)
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            env.scene.render()
            times.append(time.perf_counter() - start)
    return float(np.median(times) * 1000)


def collect_seconds(tasks: list[str], demos: int, workers: int, progress: bool = True) -> float:
    with tempfile.TemporaryDirectory(prefix="experact-bench-") as root:
        start = time.perf_counter()
        results = collect(tasks, demos, root, workers=workers, progress=progress)
        elapsed = time.perf_counter() - start
    failed = [r for r in results if r.path is None]
    if failed:
        raise RuntimeError(f"{len(failed)} demos could not be collected: {failed[0].error}")
    return elapsed


def run(tasks: list[str], seeds: int = 20, demos: int = 10, workers: int = 2, progress: bool = True) -> dict:
    report = {"tasks": expert_success(tasks, seeds, workers, progress), "seeds": seeds, "workers": workers}
    report["render_ms"] = render_ms()
    report["collect_demos_per_task"] = demos
    report["collect_s"] = collect_seconds(tasks, demos, workers, progress) if demos > 0 else None
    return report
