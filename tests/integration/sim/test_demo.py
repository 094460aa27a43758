"""Demos (sim/demo.py): deterministic, keyframes at every gripper change, atomic files, clear errors on damage."""

import json

import numpy as np
import pytest

from sim.demo import DemoError, load_demo, record_demo, save_demo

TASK = "meat_off_grill"


@pytest.fixture(scope="module")
def demo():
    return record_demo(TASK, seed=2, frame_every=20)


def test_same_seed_gives_an_identical_demo(demo):
    again = record_demo(TASK, seed=2, frame_every=20)
    assert json.dumps(again.meta["steps"]) == json.dumps(demo.meta["steps"])
    assert again.keyframes == demo.keyframes
    for key, array in demo.frames.items():
        assert np.array_equal(array, again.frames[key]), key


def test_keyframes_include_every_gripper_change(demo):
    gripper = [s["gripper_open"] for s in demo.steps]
    changes = [i for i in range(1, len(gripper)) if gripper[i] != gripper[i - 1]]
    assert len(changes) == 2  # close on the meat, open beside the grill
    assert set(changes) <= set(demo.keyframes)
    assert demo.keyframes[-1] == len(demo.steps) - 1
    assert all(k in demo.frame_steps for k in demo.keyframes)


def test_every_step_has_an_expert_phase_and_state(demo):
    from sim.tasks import PHASES

    for step in demo.steps:
        assert step["phase"] in PHASES
        assert len(step["joint_velocities"]) == 7 and len(step["gripper_pose"]) == 7
        assert set(step["bodies"]) >= {"grill", "chicken", "steak"}
    phases = [w["phase"] for w in demo.meta["waypoints"]]
    # RLBench's five waypoints: the gripper opens where the place ends
    assert phases == ["approach", "grasp", "lift", "move", "place"]


def test_keyframe_actions_and_observations(demo):
    first = demo.keyframes[0]
    action = demo.keyframe_action(first)
    obs = demo.observation(first)
    obs.validate(image_size=128)
    assert np.allclose(obs.gripper_pose[:3], action.position)
    with pytest.raises(KeyError):
        demo.observation(next(i for i in range(len(demo.steps)) if i not in demo.frame_steps))


def test_save_load_round_trip(demo, tmp_path):
    path = save_demo(demo, tmp_path)
    assert path == tmp_path / TASK / "seed_000002"
    assert not [p for p in path.parent.iterdir() if p.name.startswith(".")], "temporary folder left behind"
    loaded = load_demo(path)
    assert loaded.meta["instructions"] == demo.meta["instructions"]
    for key, array in demo.frames.items():
        assert np.array_equal(loaded.frames[key], array)


def test_truncated_frames_fail_with_the_file_named(demo, tmp_path):
    path = save_demo(demo, tmp_path)
    frames = path / "frames.npz"
    data = frames.read_bytes()
    frames.write_bytes(data[: len(data) // 2])
    with pytest.raises(DemoError, match="frames.npz"):
        load_demo(path)


def test_corrupt_or_missing_episode_file_fails_clearly(demo, tmp_path):
    path = save_demo(demo, tmp_path)
    (path / "episode.json").write_text('{"format": "experact-demo/1", "task": ')
    with pytest.raises(DemoError, match="episode.json.*not valid JSON"):
        load_demo(path)
    (path / "episode.json").unlink()
    with pytest.raises(DemoError, match="episode.json.*missing"):
        load_demo(path)


def test_colour_changes_are_recorded_and_restored():
    """A lit bulb or pressed button must not show in frames rendered for earlier steps."""
    from sim.env import TaskEnv

    with TaskEnv(TASK) as env:
        env.reset(0, render=False)
        scene = env.scene
        before = scene.low_dim_state()
        scene.set_color("grill", -1, (0.0, 1.0, 0.0))
        after = scene.low_dim_state()
        assert after["colors"] == {"grill:-1": [0.0, 1.0, 0.0, 1.0]}
        green = scene.render(("front",))["front"].rgb
        scene.restore_visual_state(before)
        restored = scene.render(("front",))["front"].rgb
        scene.restore_visual_state(after)
        assert np.array_equal(scene.render(("front",))["front"].rgb, green)
        assert not np.array_equal(restored, green)
