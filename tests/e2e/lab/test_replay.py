"""`experact replay`: a logged episode stepped again in the simulator, what it held and went to."""

import json
import subprocess

import pytest

from tests.support.cli import EXPERACT


def run(*args, cwd=None):
    return subprocess.run([EXPERACT, *args], capture_output=True, text=True, timeout=600, cwd=cwd)


@pytest.fixture(scope="module")
def oracle_log(tmp_path_factory):
    """The scripted expert's evaluation log: two meat_off_grill episodes, both successes."""
    out = tmp_path_factory.mktemp("oracle")
    result = run(
        "eval",
        "--agent",
        "oracle",
        "--tasks",
        "meat_off_grill",
        "--episodes",
        "2",
        "--workers",
        "1",
        "--out",
        str(out),
    )
    assert result.returncode == 0, result.stderr
    return out / "episodes.jsonl"


def test_replay_reproduces_the_log_and_names_what_was_held(oracle_log):
    rows = [json.loads(line) for line in oracle_log.read_text().splitlines()]
    report = json.loads(run("replay", str(oracle_log), "--json").stdout)
    assert report["summary"]["meat_off_grill"]["episodes"] == 2
    assert report["summary"]["meat_off_grill"]["reproduced"] == 2
    for row, episode in zip(rows, report["episodes"]):
        assert (episode["seed"], episode["replayed_success"], episode["reproduced"]) == (
            row["seed"],
            True,
            True,
        )
        assert len(episode["steps"]) == row["steps"]
        # The expert holds the meat its instruction names, and nothing once it has let go.
        meat = "chicken" if "chicken" in row["instruction"] else "steak"
        assert episode["first_held"] == meat
        grasp = next(s for s in episode["steps"] if s["held"])
        assert not grasp["gripper_open"] and grasp["nearest"] == meat and grasp["nearest_m"] < 0.02
        assert episode["steps"][-1]["held"] is None
    only = json.loads(run("replay", str(oracle_log.parent), "--seed", str(rows[1]["seed"]), "--json").stdout)
    assert [e["seed"] for e in only["episodes"]] == [rows[1]["seed"]]


def test_a_log_the_replay_does_not_reproduce_says_so(oracle_log, tmp_path):
    row = json.loads(oracle_log.read_text().splitlines()[0])
    row["actions"] = row["actions"][:2]  # the expert's approach and grasp only: the meat stays on the grill
    log = tmp_path / "episodes.jsonl"
    log.write_text(json.dumps(row) + "\n")
    result = run("replay", str(log))
    assert result.returncode == 0, result.stderr
    assert "the replay drifted" in result.stdout and "| 1 | close |" in result.stdout


@pytest.mark.parametrize(
    "content, message",
    [
        (None, "no such episode log"),
        ("not json\n", ":1: not JSON"),
        ('{"task": "meat_off_grill", "seed": 0}\n', ":1: an episode needs variation, actions"),
        (
            '{"task": "open_the_fridge", "seed": 0, "variation": 0, "actions": []}\n',
            "unknown task 'open_the_fridge'",
        ),
        (
            '{"task": "meat_off_grill", "seed": 0, "variation": 0, "actions": [{"position": [0, 0]}]}\n',
            ":1: a malformed action",
        ),
    ],
)
def test_bad_logs_are_a_clear_error(tmp_path, content, message):
    log = tmp_path / "episodes.jsonl"
    if content is not None:
        log.write_text(content)
    result = run("replay", str(log), cwd=tmp_path)
    assert result.returncode == 2 and message in result.stderr
