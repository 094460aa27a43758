"""Closed-loop evaluation: agents act keyframe by keyframe in the simulator on held-out seeds.

Each episode resets a task on a seed from `EVAL_SEED_BASE` up (never a training seed), gives
the agent the instruction (the first template, or one drawn per episode with multi-language),
executes its actions through the motion layer, and ends on success, on a failed action (the
paper's classes: invalid path / IK failure, outside the workspace, collision) or at max steps.
Episodes run in worker processes, each with its own simulator; an agent is built once per
worker from an `AgentSpec`. A crashing worker marks its episode failed and the run goes on.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import time
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from tqdm import tqdm

from backend.evaluation.baselines import DiscretizedOracleAgent, OracleAgent, RandomAgent
from sim.actions import Action, Failure
from sim.collect import EVAL_SEED_BASE
from sim.env import TaskEnv
from sim.files import write_atomic
from sim.tasks import Waypoint, get_task

if TYPE_CHECKING:
    from model.decoding import Decoding

FAILURE_REASONS = (
    Failure.MAX_STEPS.value,
    Failure.INVALID_PATH.value,
    Failure.OUT_OF_WORKSPACE.value,
    Failure.IK_FAILED.value,
    Failure.COLLISION.value,
    "agent_finished",
    "agent_error",
    "worker_crash",
)


# How an agent's collision flag is taken: "predicted", as the agent predicts it (the project's rule);
# "ignored", every action ignores collisions (the Ex-PerAct authors' agent: its get_action appends
# ignore_collisions = 1 to every action, so RLBench plans its paths without a collision check; the
# rule the paper's figures were made under).
COLLISION_RULES = ("predicted", "ignored")


@dataclass(frozen=True)
class AgentSpec:
    """How a worker builds its agent: a checkpoint, the scripted expert, uniform random
    actions, or a picklable factory `make(env) -> agent` for agents of your own."""

    kind: str  # checkpoint | oracle | random | factory
    path: str | None = None
    factory: Callable | None = None
    force_code: int | None = None  # interventions over a whole evaluation (checkpoint agents)
    ban_codes: tuple[int, ...] = ()
    discretize: str | None = (
        None  # oracle only: a config spec or checkpoint whose action resolution it snaps to
    )
    decoding: Decoding | None = (
        None  # checkpoint agents: how heads become actions (model/decoding.py); None: the checkpoint's
    )
    collisions: str = "predicted"  # COLLISION_RULES

    def __post_init__(self):
        if self.collisions not in COLLISION_RULES:
            raise ValueError(
                f"unknown collision rule {self.collisions!r}; choose from {', '.join(COLLISION_RULES)}"
            )

    def act_options(self) -> dict:
        options = {}
        if self.force_code is not None:
            options["force_code"] = self.force_code
        if self.ban_codes:
            options["ban_codes"] = tuple(self.ban_codes)
        return options

    def label(self) -> str:
        if self.kind == "checkpoint":
            return f"{self.path} ({self.decoding.label})" if self.decoding is not None else self.path
        return f"{self.kind} on {self.discretize}'s grid" if self.discretize else self.kind


@dataclass
class EpisodeResult:
    task: str
    seed: int
    variation: int | None = None
    instruction: str | None = None
    success: bool = False
    failure: str | None = None
    steps: int = 0
    seconds: float = 0.0
    codes: list = field(default_factory=list)
    actions: list = field(default_factory=list)
    forced: list = field(default_factory=list)  # per step: the code was an intervention, not the agent's
    phases: list = field(default_factory=list)  # per step: the expert phase it matches (see label_phase)
    no_op_avoided: list = field(
        default_factory=list
    )  # per step: a no-op was moved away (Decoding.no_op_radius)
    grasp_axis_prior: list = field(
        default_factory=list
    )  # per step: a grasp read under the prior (Decoding.grasp_axis)
    nearest: list = field(
        default_factory=list
    )  # per step: the task part the action's target ended nearest to
    error: str | None = None


_AGENTS: dict = {}  # per worker process: the agent built for a spec, kept across episodes


def build_agent(spec: AgentSpec, env: TaskEnv, seed: int):
    if spec.kind == "oracle":
        return DiscretizedOracleAgent(env, spec.discretize) if spec.discretize else OracleAgent(env)
    if spec.kind == "random":
        return RandomAgent(seed)
    if spec.kind == "factory":
        return spec.factory(env)
    if spec.kind == "checkpoint":
        key = (spec.path, spec.decoding)
        if key not in _AGENTS:
            from model.agent import Agent

            _AGENTS[key] = Agent.load(spec.path, decoding=spec.decoding)
        return _AGENTS[key]
    raise ValueError(f"unknown agent kind {spec.kind!r}")


@dataclass
class Outcome:
    success: bool = False
    failure: str | None = None
    steps: int = 0
    observation: object = None  # the last observation (None after a failed action)


def play(
    env: TaskEnv,
    agent,
    observation,
    instruction: str,
    max_steps: int,
    render: bool = True,
    on_step: Callable | None = None,
    collisions: str = "predicted",
    **act_options,
) -> Outcome:
    """Let `agent` act keyframe by keyframe from `observation` until success, a failed action
    or `max_steps`, its collision flag taken under the rule `collisions` (COLLISION_RULES).
    `on_step(t, observation, action, trace, step_result)` sees every step (the action as executed)."""
    outcome = Outcome(observation=observation)
    finished = False
    while outcome.steps < max_steps:
        try:
            action, trace = agent.act(observation, instruction, **act_options)
        except StopIteration:
            finished = True
            break
        if collisions == "ignored" and not action.ignore_collisions:
            action = Action.make(
                action.position, action.quaternion, action.gripper_open, ignore_collisions=True
            )
        step = env.step(action, render=render)
        if on_step is not None:
            on_step(outcome.steps, observation, action, trace, step)
        outcome.steps += 1
        if step.failure is not None:
            outcome.failure, outcome.observation = step.failure.value, None
            return outcome
        observation = outcome.observation = step.observation
        if step.success:
            outcome.success = True
            return outcome
    # Let things come to rest before the last check, as RLBench steps on after the last waypoint.
    env.scene.settle(env.task.settle_seconds)
    outcome.success = env.success()
    if not outcome.success:
        outcome.failure = "agent_finished" if finished else Failure.MAX_STEPS.value
    return outcome


PHASE_RADIUS_M = 0.05  # an action labelled with an expert phase targets that waypoint within this


def expert_plan(task: str, seed: int, variation: int, image_size: int) -> list[Waypoint]:
    """The scripted expert's waypoints from this layout, run in a simulator of its own (no cameras)."""
    with TaskEnv(task, image_size=image_size) as env:
        env.reset(seed, variation, render=False)
        plan = []
        for waypoint in env.expert():
            plan.append(waypoint)
            if env.step(waypoint.action, render=False).failure is not None:
                break
    return plan


def label_phase(action: Action, plan: list[Waypoint], radius: float = PHASE_RADIUS_M) -> str | None:
    """The phase of the expert waypoint nearest to the action's target among those with the same
    gripper state, when it is within `radius`; None when the action matches no expert step."""
    best, best_distance = None, radius
    for waypoint in plan:
        if waypoint.action.gripper_open != action.gripper_open:
            continue
        distance = float(np.linalg.norm(np.subtract(waypoint.action.position, action.position)))
        if distance <= best_distance:
            best, best_distance = waypoint.phase, distance
    return best


PHRASINGS = ("templates", "paraphrases")  # the instructions an evaluation gives (sim/tasks: Task.paraphrases)


def run_episode(
    spec: AgentSpec,
    task: str,
    seed: int,
    max_steps: int,
    multi_language: bool,
    image_size: int,
    expert_phases: bool = False,
    phrasings: str = "templates",
) -> EpisodeResult:
    start = time.perf_counter()
    result = EpisodeResult(task=task, seed=seed)
    try:
        with TaskEnv(task, image_size=image_size) as env:
            agent = build_agent(spec, env, seed)
            render = getattr(agent, "needs_observation", True)
            observation = env.reset(seed, render=render)
            said = env.instructions if phrasings == "templates" else env.task_cls.paraphrased(env.variation)
            rng = np.random.default_rng([seed, 2])
            instruction = said[int(rng.integers(len(said)))] if multi_language else said[0]
            result.variation, result.instruction = env.variation, instruction
            # Phase labels: every step against the expert's whole plan from this layout, or (cheap)
            # step 0 only, with the expert's first waypoint (its generator reads the scene, moves nothing).
            plan = expert_plan(task, seed, env.variation, image_size) if expert_phases else None
            first = None if plan is not None else next(iter(env.expert()), None)
            agent.reset()

            def record(t, observation, action, trace, step):
                result.actions.append(action.to_dict())
                result.codes.append(getattr(trace, "code", None))
                result.forced.append(bool(getattr(trace, "forced", False)))
                result.no_op_avoided.append(bool(getattr(trace, "no_op_avoided", False)))
                result.grasp_axis_prior.append(bool(getattr(trace, "grasp_axis_prior", False)))
                result.phases.append(
                    label_phase(action, plan)
                    if plan is not None
                    else first.phase
                    if t == 0 and first is not None
                    else None
                )
                result.nearest.append(
                    env.nearest_part(action.position)[0]
                )  # read after the step: where it ended

            outcome = play(
                env,
                agent,
                observation,
                instruction,
                max_steps,
                render=render,
                on_step=record,
                collisions=spec.collisions,
                **spec.act_options(),
            )
            result.success, result.failure, result.steps = outcome.success, outcome.failure, outcome.steps
    except Exception as exc:  # the agent or the simulator broke: this episode fails, the run goes on
        result.success, result.failure, result.error = False, "agent_error", f"{type(exc).__name__}: {exc}"
    result.seconds = time.perf_counter() - start
    return result


def episode_plan(tasks: list[str], episodes: int, seed_base: int = EVAL_SEED_BASE) -> list[tuple[str, int]]:
    return [(task, seed_base + i) for task in tasks for i in range(episodes)]


def evaluate(
    spec: AgentSpec,
    tasks: list[str],
    episodes: int = 25,
    max_steps: int = 25,
    workers: int = 2,
    multi_language: bool = False,
    image_size: int = 128,
    seed_base: int = EVAL_SEED_BASE,
    progress: bool = True,
    log_path: str | os.PathLike | None = None,
    expert_phases: bool = False,
    phrasings: str = "templates",
    finished: Iterable[EpisodeResult] = (),
) -> list[EpisodeResult]:
    """Run every (task, seed) of the plan; results in plan order (deterministic for a seed list).
    `expert_phases` labels every step with the expert phase it matches (one expert run per episode);
    `phrasings` "paraphrases" gives each task's paraphrases instead of its templates. `finished` are
    episodes a killed run of this same agent and settings logged (`finished_episodes`): those of the
    plan are kept, not run again (an episode is a pure function of them and its seed)."""
    if phrasings not in PHRASINGS:
        raise ValueError(f"unknown phrasings {phrasings!r}; choose from {PHRASINGS}")
    missing = [task for task in tasks if phrasings == "paraphrases" and not get_task(task).paraphrases]
    if missing:
        raise ValueError(f"no paraphrases for {', '.join(missing)}")
    plan = episode_plan(tasks, episodes, seed_base)
    kept = {(r.task, r.seed): r for r in finished}
    results: dict[int, EpisodeResult] = {i: kept[key] for i, key in enumerate(plan) if key in kept}
    bar = tqdm(total=len(plan), initial=len(results), desc="eval", unit="episode", disable=not progress)
    log = open(log_path, "a") if log_path else None

    def record(index: int, result: EpisodeResult) -> None:
        results[index] = result
        if log:
            log.write(json.dumps(asdict(result)) + "\n")
            log.flush()
        bar.update()

    def submit_all(indices: list[int], pool_workers: int) -> list[int]:
        """Run episodes in one pool; the indices a dead worker left unfinished come back."""
        broken = []
        # Fresh worker processes (forkserver, not fork): forking a process that has already run
        # torch's thread pools (e.g. `reproduce`, which trains first) can deadlock the child.
        with ProcessPoolExecutor(
            max_workers=pool_workers, mp_context=multiprocessing.get_context("forkserver")
        ) as pool:
            futures = {
                i: pool.submit(
                    run_episode,
                    spec,
                    *plan[i],
                    max_steps,
                    multi_language,
                    image_size,
                    expert_phases,
                    phrasings,
                )
                for i in indices
            }
            for i, future in futures.items():
                try:
                    record(i, future.result())
                except BrokenProcessPool:
                    broken.append(i)
        return broken

    try:
        # A dead worker takes its pool down with every unfinished episode; each of those runs
        # again alone, so the one that kills its worker is told apart from its neighbours.
        todo = [i for i in range(len(plan)) if i not in results]
        for i in submit_all(todo, max(1, workers)) if todo else ():
            if submit_all([i], 1):
                task, seed = plan[i]
                record(
                    i,
                    EpisodeResult(
                        task=task,
                        seed=seed,
                        failure="worker_crash",
                        error="the worker process died during this episode",
                    ),
                )
    finally:
        bar.close()
        if log:
            log.close()
    return [results[i] for i in range(len(plan))]


def log_to_store(store, results: list[EpisodeResult], spec: AgentSpec, identity: dict, max_steps: int) -> int:
    """Every episode and its steps into the database (source `eval`), one transaction each."""
    name = f"eval:{spec.label()}:{identity.get('text_encoder', {}).get('fingerprint', '-')}"
    run_id = store.ensure_run(name, spec.label(), identity)
    for result in results:
        count = len(result.actions)  # logs written before the forced, phase and nearest fields have none
        forced = result.forced if len(result.forced) == count else [False] * count
        phases = result.phases if len(result.phases) == count else [None] * count
        nearest = result.nearest if len(result.nearest) == count else [None] * count
        steps = [
            {
                "t": t,
                "skill_code": code,
                "action": action,
                "forced": was_forced,
                "phase": phase,
                "nearest": part,
            }
            for t, (code, action, was_forced, phase, part) in enumerate(
                zip(result.codes, result.actions, forced, phases, nearest)
            )
        ]
        store.record_episode(
            result.task,
            result.instruction or "",
            "eval",
            steps,
            result.success,
            result.failure,
            result.seconds,
            variation=result.variation,
            seed=result.seed,
            run_id=run_id,
            max_steps=max_steps,
        )
    return len(results)


def read_episode_log(path: str | os.PathLike) -> list[EpisodeResult]:
    """The episodes.jsonl an evaluation wrote (for seeding a database from a shipped run)."""
    names = {f.name for f in fields(EpisodeResult)}
    results = []
    for number, line in enumerate(Path(path).read_text().splitlines(), start=1):
        try:
            row = json.loads(line)
            results.append(EpisodeResult(**{k: v for k, v in row.items() if k in names}))
        except (json.JSONDecodeError, TypeError) as exc:
            raise ValueError(f"{path}:{number}: not an episode record ({exc})") from None
    return results


def finished_episodes(path: Path) -> list[EpisodeResult]:
    """The episodes a killed evaluation logged, for it to resume from. The log is rewritten
    (atomically) without what the kill may have left: a torn last line, and the episodes marked
    `worker_crash` (a kill takes the workers down with it), which run again."""
    lines = path.read_text().splitlines(keepends=True)
    kept = lines if not lines or lines[-1].endswith("\n") else lines[:-1]
    kept = [line for line in kept if json.loads(line).get("failure") != "worker_crash"]
    if kept != lines:
        write_atomic(path, "".join(kept))
    return read_episode_log(path)
