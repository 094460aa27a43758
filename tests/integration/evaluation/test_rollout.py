"""The closed-loop evaluation harness through its library entry point: oracle and random agents, crashes, seeds, phases, resuming."""

import json
import os
from dataclasses import asdict

from backend.evaluation.baselines import OracleAgent
from backend.evaluation.rollout import AgentSpec, EpisodeResult, evaluate, finished_episodes
from backend.evaluation.summary import summarize
from sim.collect import EVAL_SEED_BASE
from sim.tasks import PHASES, TASK_NAMES


def crash_on_second_seed(env):
    """A test agent whose worker process dies on one seed (as a segfault would)."""

    class Crashing(OracleAgent):
        def act(self, observation, instruction):
            if env.seed == EVAL_SEED_BASE + 1:
                os._exit(1)
            return super().act(observation, instruction)

    return Crashing(env)


def test_oracle_agent_solves_every_task():
    results = evaluate(AgentSpec("oracle"), list(TASK_NAMES), episodes=2, workers=2, progress=False)
    summary = summarize(results, AgentSpec("oracle"))
    assert summary["mean"] == 1.0, {t: r["failures"] for t, r in summary["tasks"].items()}
    assert all(r.seed >= EVAL_SEED_BASE for r in results)  # held-out seeds only


def test_random_agent_fails_with_reasons():
    results = evaluate(
        AgentSpec("random"),
        ["meat_off_grill", "open_drawer"],
        episodes=3,
        max_steps=5,
        workers=2,
        progress=False,
    )
    summary = summarize(results, AgentSpec("random"))
    assert summary["mean"] == 0.0
    for row in summary["tasks"].values():
        assert sum(row["failures"].values()) == row["episodes"]
        assert set(row["failures"]) <= {"invalid_path", "out_of_workspace", "max_steps"}


def test_a_worker_crash_fails_that_episode_and_the_run_goes_on():
    results = evaluate(
        AgentSpec("factory", factory=crash_on_second_seed),
        ["meat_off_grill"],
        episodes=3,
        workers=2,
        progress=False,
    )
    assert [r.failure for r in results] == [None, "worker_crash", None]
    assert [r.success for r in results] == [True, False, True]


def test_results_are_identical_for_the_same_seeds():
    runs = [
        evaluate(AgentSpec("oracle"), ["slide_block_to_color_target"], episodes=2, workers=w, progress=False)
        for w in (1, 2)
    ]
    strip = [[{k: v for k, v in asdict(r).items() if k != "seconds"} for r in run] for run in runs]
    assert strip[0] == strip[1]


def test_expert_phases_label_the_steps_that_match_the_expert():
    oracle = evaluate(
        AgentSpec("oracle"), ["open_drawer"], episodes=1, workers=1, progress=False, expert_phases=True
    )[0]
    assert oracle.success and len(oracle.phases) == oracle.steps  # its actions are the expert's own waypoints
    assert all(phase in PHASES for phase in oracle.phases) and "pull" in oracle.phases
    random = evaluate(
        AgentSpec("random"), ["open_drawer"], episodes=1, max_steps=3, workers=1, progress=False
    )[0]
    assert (
        len(random.phases) == random.steps and random.phases[0] in PHASES
    )  # step 0: the expert's first phase
    assert all(phase is None for phase in random.phases[1:])


def test_a_killed_evaluation_resumes_from_its_episode_log(tmp_path):
    log = tmp_path / "episodes.jsonl"
    tasks = ["open_drawer", "turn_tap"]
    whole = evaluate(AgentSpec("oracle"), tasks, episodes=2, workers=2, progress=False, log_path=log)
    lines = log.read_text().splitlines(keepends=True)
    crashed = json.dumps(
        asdict(EpisodeResult(task=whole[3].task, seed=whole[3].seed, failure="worker_crash"))
    )
    # what a kill leaves: two episodes, one a kill took down, and half a line
    log.write_text(lines[0] + lines[1] + crashed + "\n" + lines[2][: len(lines[2]) // 2])
    kept = {(row["task"], row["seed"]): row for row in map(json.loads, lines[:2])}

    resumed = evaluate(
        AgentSpec("oracle"),
        tasks,
        episodes=2,
        workers=2,
        progress=False,
        log_path=log,
        finished=finished_episodes(log),
    )
    assert [(r.task, r.seed, r.success) for r in resumed] == [(r.task, r.seed, r.success) for r in whole]
    rows = [json.loads(line) for line in log.read_text().splitlines()]
    assert sorted((row["task"], row["seed"]) for row in rows) == sorted((r.task, r.seed) for r in whole)
    assert all(row["failure"] != "worker_crash" for row in rows)
    for row in rows[:2]:  # the two logged before the kill were kept, not run again
        assert row["seconds"] == kept[row["task"], row["seed"]]["seconds"]
