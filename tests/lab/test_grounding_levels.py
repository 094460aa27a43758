"""`experact bench grounding` and `experact bench text`: the language probes, end to end."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from backend.lab.grounding_levels import HIT_RADIUS, held_out_pair, variation_for
from sim.env import TaskEnv
from sim.tasks import TASK_NAMES, get_task
from sim.tasks.grounding import COLOR_PAIRS

pytestmark = pytest.mark.e2e

EXPERACT = str(Path(sys.executable).parent / "experact")


def run(*args):
    result = subprocess.run([EXPERACT, *args], capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    return result


@pytest.mark.integration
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


@pytest.mark.unit
def test_relational_held_out_pairings_never_appear_in_training():
    training = {variation_for("relational", seed, held_out=False) for seed in range(200)}
    held = {variation_for("relational", seed, held_out=True) for seed in range(1_000_000, 1_000_200)}
    assert training and held and not training & held
    assert (
        all(held_out_pair(v) for v in held)
        and 0.1 < np.mean([held_out_pair(v) for v in range(len(COLOR_PAIRS))]) < 0.3
    )
    direct = [variation_for("direct", seed, held_out=False) for seed in range(20)]
    assert sorted(direct) == list(range(20))  # training names every colour


def test_bench_grounding_collects_trains_and_scores_held_out_layouts(tmp_path):
    out = tmp_path / "grounding"
    args = (
        "bench",
        "grounding",
        "--config",
        "tiny",
        "--levels",
        "direct",
        "--demos",
        "3",
        "--steps",
        "4",
        "--episodes",
        "3",
        "--out",
        str(out),
        "--json",
    )
    report = json.loads(run(*args).stdout)["direct"]
    assert report["episodes"] == 3 and 0.0 <= report["accuracy"] <= 1.0 and report["median_error_m"] > 0
    assert report["text_encoder"] == "all-MiniLM-L6-v2" and report["seconds"] > 0
    assert len(list((out / "direct" / "demos" / "reach_named_block").iterdir())) == 3
    assert (out / "direct" / "run" / "checkpoint.pt").is_file()
    again = json.loads(run(*args).stdout)["direct"]  # resumed: nothing recollected or retrained
    assert again["accuracy"] == report["accuracy"] and again["collect_seconds"] < report["collect_seconds"]
    bad = subprocess.run(
        [EXPERACT, "bench", "grounding", "--levels", "sideways"], capture_output=True, text=True
    )
    assert bad.returncode == 2 and "--levels" in bad.stderr


def test_bench_text_tells_an_encoder_that_reads_words_from_one_that_reads_sentences():
    report = json.loads(run("bench", "text", "--encoders", "minilm,clip-random", "--json").stdout)
    minilm, random_tower = report["minilm"]["kinds"], report["clip-random"]["kinds"]
    assert set(minilm) == {"colour", "drawer", "number", "side", "object"}
    for cells in (*minilm.values(), *random_tower.values()):
        assert {"same_word_cos", "other_word_cos", "nearest_neighbour_accuracy"} <= set(cells)
    # MiniLM keeps a colour the same across phrasings; the random tower's colour follows the phrasing
    assert minilm["colour"]["same_word_cos"] > minilm["colour"]["other_word_cos"] + 0.5
    assert random_tower["colour"]["same_word_cos"] < random_tower["colour"]["other_word_cos"]
    assert report["minilm"]["identity"]["weights_sha256"]
    bad = subprocess.run([EXPERACT, "bench", "text", "--encoders", "bert"], capture_output=True, text=True)
    assert bad.returncode == 2 and "--encoders" in bad.stderr
