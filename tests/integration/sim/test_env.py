"""The environment moving the arm to a keyframe (sim/env.py): reaching, and the failure reasons."""

import numpy as np
import pytest

from sim.actions import Action, Failure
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


def test_unreachable_target_is_an_invalid_path(env):
    env.reset(0, render=False)
    # Inside the scene bounds but 0.95 m from the shoulder: beyond the Panda's reach.
    result = env.step(Action.make((0.68, 0.45, 0.8), quat_down(), True), render=False)
    assert result.failure is Failure.INVALID_PATH and result.done


def test_a_pose_inside_the_grill_is_an_invalid_path_even_by_planning(env):
    env.reset(0, render=False)
    grill = env.task.center
    inside = (grill[0], grill[1], TABLE_HEIGHT + 0.03)  # inside the grill box
    assert env.step(Action.make(inside, quat_down(), True), render=False).failure is Failure.INVALID_PATH
    # The checks ran on a copy of the state: the arm has not moved.
    position, _ = env.scene.robot.tcp_pose()
    assert position[2] > TABLE_HEIGHT + 0.3


def _beside_the_grill(env, side: float) -> np.ndarray:
    """A pose low beside the grill, past its long side (`side` +1 or -1), in the grill's frame."""
    from sim.geometry import rotate_z
    from sim.tasks.meat_off_grill import GRILL_HALF

    xy = env.task.center + rotate_z((0.0, side * (GRILL_HALF[1] + 0.12), 0.0), env.task.yaw)[:2]
    return np.array([*xy, TABLE_HEIGHT + 0.06])


def _poses(env) -> dict:
    from sim.objects import base_pose

    return {name: base_pose(env.scene.client, body)[0] for name, body in env.scene.bodies.items()}


def test_a_straight_path_through_the_grill_is_planned_around_it(env):
    env.reset(0, render=False)
    near, far = _beside_the_grill(env, -1.0), _beside_the_grill(env, 1.0)
    assert (
        env.step(
            Action.make(near, quat_down(env.task.yaw), True, ignore_collisions=True), render=False
        ).failure
        is None
    )
    before = _poses(env)
    # the same move ignoring collisions would drive through the grill and the meat on it
    result = env.step(Action.make(far, quat_down(env.task.yaw), True), render=False)
    assert result.failure is None and env.scene.motions[-1].planned and len(env.scene.motions[-1].path) > 2
    position, _ = env.scene.robot.tcp_pose()
    assert np.linalg.norm(position - far) < 0.01
    after = _poses(env)
    assert all(np.linalg.norm(after[name] - before[name]) < 0.005 for name in before)  # nothing was pushed
    # on a free straight line no plan is needed
    assert (
        env.step(Action.make(far + [0, 0, 0.1], quat_down(env.task.yaw), True), render=False).failure is None
    )
    assert not env.scene.motions[-1].planned


def test_a_plan_is_the_same_for_the_same_seed():
    paths = []
    for _ in range(2):
        with TaskEnv("meat_off_grill") as fresh:
            fresh.reset(0, render=False)
            near, far = _beside_the_grill(fresh, -1.0), _beside_the_grill(fresh, 1.0)
            fresh.step(
                Action.make(near, quat_down(fresh.task.yaw), True, ignore_collisions=True), render=False
            )
            fresh.step(Action.make(far, quat_down(fresh.task.yaw), True), render=False)
            paths.append((fresh.scene.motions[-1].path, fresh.scene.robot.arm_q().tolist()))
    assert paths[0][0] and paths[0] == paths[1]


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
