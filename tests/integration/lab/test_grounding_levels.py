"""The grounding probes in the simulator: one keyframe each, a hit only on the named block."""

import numpy as np
import pytest

from backend.lab.grounding_levels import HIT_RADIUS
from sim.env import TaskEnv
from sim.tasks import TASK_NAMES, get_task


@pytest.mark.parametrize("task", ["reach_named_block", "reach_behind_block"])
def test_each_probe_is_one_keyframe_that_only_the_named_block_is_a_hit_for(task):
    from sim.objects import base_pose

    assert task not in TASK_NAMES  # a probe, not one of the eight
    with TaskEnv(task, image_size=32) as env:
        for variation in (0, 1, 2):
            env.reset(5, variation, render=False)
            waypoints = list(env.expert())
            assert len(waypoints) == 1
            assert env.step(waypoints[0].action, render=False).failure is None and env.success()
            named = get_task(task).variation_words(variation)
            assert all(word in env.instructions[0] for word in named)
            goal = env.task.goal
            at, candidates = zip(*env.task.candidates())
            assert np.array_equal(candidates[0], goal) and at[0] == named[0]
            # relational: the named block's two sides (one a target) are candidates, each block once a target
            assert at.count(named[0]) == (1 if task == "reach_named_block" else 2)
            blocks = {color: base_pose(env.scene.client, body)[0] for color, body in env.task.blocks.items()}
            # every other block is more than a hit away from the keyframe: the words must pick it
            assert all(
                np.linalg.norm(goal - xyz) > HIT_RADIUS for color, xyz in blocks.items() if color != named[0]
            )
            if task == "reach_named_block":
                assert np.linalg.norm(goal[:2] - blocks[named[0]][:2]) < 1e-3
            else:  # behind the named block, on the far side from the named target
                target = next(b for n, b in env.scene.bodies.items() if n == f"{named[1]}_target")
                to_target = base_pose(env.scene.client, target)[0][:2] - blocks[named[0]][:2]
                assert np.dot(goal[:2] - blocks[named[0]][:2], to_target) < 0
