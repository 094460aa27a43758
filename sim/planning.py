"""Joint-space motion planning for a keyframe the straight path cannot reach, as RLBench plans.

RLBench moves to a keyframe along a linear path when one exists and otherwise plans a
collision-free path to it (its actions' `ignore_collisions` says whether the plan may pass through
objects); a pose with no path is its `invalid path`. Here the planner is RRT-Connect from
pybullet-planning's motion_planners (Kuffner and LaValle 2000), given our own sampling,
stepping and collision functions: the samples come from a generator seeded per plan, and the
budget is a number of iterations, so a plan is the same for the same seed on any machine. (OMPL's
Python bindings draw every sampler's seed from one process-wide generator, so a plan there
depends on what the process planned before.)

The raw RRT path is then shortcut: from each kept waypoint, the farthest later one that a free
straight joint segment reaches is kept next (deterministic; the library's smoother draws from
the global `random`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

JOINT_STEP = 0.03  # rad: the largest joint change between two checked configurations (about 2 cm at the hand)
MAX_ITERATIONS = 2000  # RRT-Connect iterations before a plan counts as not found
MAX_SECONDS = 10.0  # and a wall-clock cap, for safety only (the iteration budget is the rule)


def interpolate(a: np.ndarray, b: np.ndarray, step: float = JOINT_STEP) -> list[np.ndarray]:
    """Configurations from just after `a` to `b`, no joint moving more than `step` between two."""
    n = max(1, int(np.ceil(np.max(np.abs(b - a)) / step)))
    return [a + (b - a) * (k / n) for k in range(1, n + 1)]


def segment_free(a: np.ndarray, b: np.ndarray, collides: Callable[[np.ndarray], bool]) -> bool:
    return not any(collides(q) for q in interpolate(a, b))


def shortcut(path: list[np.ndarray], collides: Callable[[np.ndarray], bool]) -> list[np.ndarray]:
    """Greedy: keep the start, then each time the farthest later waypoint reachable in a straight line."""
    kept, i = [path[0]], 0
    while i < len(path) - 1:
        j = len(path) - 1
        while j > i + 1 and not segment_free(path[i], path[j], collides):
            j -= 1
        kept.append(path[j])
        i = j
    return kept


def plan_joint_path(
    start: Sequence[float],
    goal: Sequence[float],
    lower: Sequence[float],
    upper: Sequence[float],
    collides: Callable[[np.ndarray], bool],
    seed: int | Sequence[int],
    max_iterations: int = MAX_ITERATIONS,
    max_seconds: float = MAX_SECONDS,
) -> list[np.ndarray] | None:
    """A collision-free joint path from `start` to `goal` within the joint limits, densified to
    JOINT_STEP, or None when RRT-Connect finds none within its budget."""
    from pybullet_planning.motion_planners.rrt_connect import rrt_connect

    rng = np.random.default_rng(seed)
    low, high = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
    start, goal = np.asarray(start, dtype=float), np.asarray(goal, dtype=float)

    def sample() -> np.ndarray:
        return rng.uniform(low, high)

    def distance(a, b) -> float:
        return float(np.linalg.norm(np.asarray(a) - np.asarray(b)))

    def extend(a, b):
        return interpolate(np.asarray(a, dtype=float), np.asarray(b, dtype=float))

    def check(q) -> bool:
        return bool(collides(np.asarray(q, dtype=float)))

    raw = rrt_connect(
        start, goal, distance, sample, extend, check, max_iterations=max_iterations, max_time=max_seconds
    )
    if raw is None:
        return None
    waypoints = shortcut([np.asarray(q, dtype=float) for q in raw], check)
    dense = [waypoints[0]]
    for a, b in zip(waypoints, waypoints[1:]):
        dense.extend(interpolate(a, b))
    return dense
