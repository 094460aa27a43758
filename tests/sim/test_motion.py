"""Motion to a keyframe: reaching, the failure reasons, and bad actions."""

import numpy as np
import pytest

from sim.actions import Action, Failure, InvalidActionError
from sim.env import TaskEnv
from sim.geometry import TABLE_HEIGHT, quat_down


@pytest.fixture(scope="module")
def env():
    with TaskEnv("meat_off_grill") as env:
        yield env


def test_reaches_a_pose_and_rotates(env):
    env.reset(0, render=False)
    target = np.array([0.2, -0.15, TABLE_HEIGHT + 0.3])
    result = env.step(Action.make(target, quat_down(np.pi / 2), True), render=False)
    assert result.failure is None
    position, quaternion = env.scene.robot.tcp_pose()
    assert np.linalg.norm(position - target) < 0.01
    from sim.geometry import angle_between

    assert angle_between(quaternion, quat_down(np.pi / 2)) < np.radians(3)


def test_fingers_stay_symmetric(env):
    env.reset(0, render=False)
    position, quaternion = env.scene.robot.tcp_pose()
    env.step(Action.make(position, quaternion, gripper_open=False), render=False)
    fingers = env.scene.finger_positions()
    assert abs(fingers[0] - fingers[1]) < 1e-3


def test_target_outside_the_workspace_fails_with_reason(env):
    env.reset(0, render=False)
    result = env.step(Action.make((1.5, 0.0, 1.0), quat_down(), True), render=False)
    assert result.failure is Failure.OUT_OF_WORKSPACE and result.done and not result.success


def test_unreachable_target_is_ik_failure(env):
    env.reset(0, render=False)
    # Inside the scene bounds but 0.95 m from the shoulder: beyond the Panda's reach.
    result = env.step(Action.make((0.68, 0.45, 0.8), quat_down(), True), render=False)
    assert result.failure is Failure.IK_FAILED


def test_path_through_the_grill_is_a_collision_unless_ignored(env):
    env.reset(0, render=False)
    grill = env.task.center
    inside = (grill[0], grill[1], TABLE_HEIGHT + 0.03)  # inside the grill box
    assert env.step(Action.make(inside, quat_down(), True), render=False).failure is Failure.COLLISION
    # The check ran on a copy of the state: the arm has not moved.
    position, _ = env.scene.robot.tcp_pose()
    assert position[2] > TABLE_HEIGHT + 0.3


@pytest.mark.parametrize("position, quaternion", [
    ((np.nan, 0.0, 1.0), (0, 0, 0, 1)),
    ((0.1, 0.0, 1.0), (0, 0, 0, 0)),
    ((0.1, 0.0), (0, 0, 0, 1)),
    ((0.1, 0.0, np.inf), (0, 0, 0, 1)),
])
def test_malformed_actions_are_rejected(position, quaternion):
    with pytest.raises(InvalidActionError):
        Action.make(position, quaternion, True)


def test_step_needs_reset_and_an_action():
    with TaskEnv("meat_off_grill") as env:
        with pytest.raises(RuntimeError, match="reset"):
            env.step(Action.make((0.1, 0, 1.0), quat_down(), True))
        env.reset(0, render=False)
        with pytest.raises(TypeError):
            env.step({"position": (0.1, 0, 1.0)})


def test_unknown_task_and_variation_are_clear_errors():
    from sim.tasks import UnknownTaskError

    with pytest.raises(UnknownTaskError, match="known tasks"):
        TaskEnv("open_the_fridge")
    with TaskEnv("meat_off_grill") as env:
        with pytest.raises(ValueError, match="variations 0..1"):
            env.reset(0, variation=2)
