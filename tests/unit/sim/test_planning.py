"""The path planner (sim/planning.py): RRT-Connect around an obstacle, the same path for a seed."""

import numpy as np


def _wall(q) -> bool:
    """A made-up obstacle in joint space: joint 0 cannot pass 0.5 rad while joint 1 is below 0.6."""
    return bool(0.4 < q[0] < 0.6 and q[1] < 0.6)


def test_rrt_connect_goes_around_an_obstacle_and_repeats_for_a_seed():
    from sim.planning import plan_joint_path, segment_free

    low, high = -np.ones(7), np.ones(7)
    start, goal = np.zeros(7), np.r_[1.0, np.zeros(6)]
    assert not segment_free(start, goal, _wall)  # the straight joint path is blocked
    first = plan_joint_path(start, goal, low, high, _wall, seed=[7, 0])
    again = plan_joint_path(start, goal, low, high, _wall, seed=[7, 0])
    other = plan_joint_path(start, goal, low, high, _wall, seed=[8, 0])
    assert first is not None and other is not None
    assert np.allclose(first[0], start) and np.allclose(first[-1], goal)
    assert not any(_wall(q) for q in first)
    assert all(np.max(np.abs(b - a)) <= 0.03 + 1e-9 for a, b in zip(first, first[1:]))
    assert len(first) == len(again) and all(np.array_equal(a, b) for a, b in zip(first, again))
    assert len(first) != len(other) or any(not np.array_equal(a, b) for a, b in zip(first, other))
    enclosed = plan_joint_path(start, goal, low, high, lambda q: bool(q[0] > 0.4), seed=0, max_iterations=50)
    assert enclosed is None  # no way through: no path within the budget
