"""The simulator benchmark: expert success per task, camera render time, demo collection time."""

from __future__ import annotations

import tempfile
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np
from tqdm import tqdm

from sim.collect import EVAL_SEED_BASE, collect
from sim.env import TaskEnv


def expert_episode(task: str, seed: int) -> tuple[bool, str | None]:
    """Run the expert once without rendering; (solved, why not)."""
    with TaskEnv(task) as env:
        env.reset(seed, render=False)
        if env.success():
            return False, "success check true at reset"
        for waypoint in env.expert():
            result = env.step(waypoint.action, render=False)
            if result.failure is not None:
                return False, f"{waypoint.phase}: {result.failure.value}"
        env.scene.settle(env.task.settle_seconds)
        return env.success(), None if env.success() else "success check false after the expert"


def expert_success(tasks: list[str], seeds: int, workers: int, progress: bool = True) -> dict[str, dict]:
    """Expert success over `seeds` held-out seeds per task (no retries, unlike collection)."""
    jobs = [(task, EVAL_SEED_BASE + i) for task in tasks for i in range(seeds)]
    outcomes: dict[str, list] = {task: [] for task in tasks}
    with ProcessPoolExecutor(max_workers=max(1, workers)) as pool:
        results = pool.map(expert_episode, [j[0] for j in jobs], [j[1] for j in jobs])
        for (task, seed), (ok, why) in tqdm(zip(jobs, results), total=len(jobs), desc="expert", disable=not progress):
            outcomes[task].append((seed, ok, why))
    return {
        task: {
            "expert_success": sum(ok for _, ok, _ in rows) / len(rows),
            "failures": [{"seed": seed, "reason": why} for seed, ok, why in rows if not ok],
        }
        for task, rows in outcomes.items()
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
