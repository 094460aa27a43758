"""`experact bench grounding`: can the policy pick its target by the words, in the real simulator?

Two levels, each a one-keyframe probe task (sim/tasks/grounding.py) whose target only the words
tell: **direct** (the block the instruction names, 3-5 blocks of distinct colours) and
**relational** (behind the named block on the line away from the named target: both words set
it). Each level collects its demos with the scripted expert (rendered cameras), trains the
real policy with the real training loop (`model.train.train`) for a step budget, and scores the
first action on held-out layouts: a hit when it lies within one block (5 cm) of the expert's
keyframe. Each first action is also sorted by the candidate keyframe it lies nearest
(`chose_named`; relational: `chose_named_block`, the named block on either side, so a wrong side of
the right block is told from a wrong block). The relational level is scored on colour pairings no
training demo had; the direct level names every colour in training (its held-out part is the
layouts and the blocks beside the named one).
"""

from __future__ import annotations

import shutil
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from sim.collect import EVAL_SEED_BASE, collect_one
from sim.demo import read_meta
from sim.env import TaskEnv
from sim.objects import COLOR_NAMES
from sim.tasks.grounding import BLOCK_HALF, COLOR_PAIRS

LEVELS = {"direct": "reach_named_block", "relational": "reach_behind_block"}


@dataclass(frozen=True)
class LevelRecipe:
    """What a level trains by default: settings on the shipped design, layouts and steps, as measured
    in docs/lab/grounding.md."""

    settings: str  # FIELD=VALUE[:...]
    demos: int
    steps: int


LEVEL_RECIPES = {
    # row 29: 95% in 6.6 minutes with collection
    "direct": LevelRecipe("color_swap=0.5:lr=0.01", demos=120, steps=1000),
    # row 25, the best measured (42.5%, about 17 minutes): no design has reached the bar on this level
    "relational": LevelRecipe("color_swap=0.5", demos=120, steps=3000),
}
HIT_RADIUS = 2 * BLOCK_HALF  # one block
FRAME_EVERY = 10


def held_out_pair(variation: int) -> bool:
    """About a fifth of the (block, target) colour pairings never appear in relational training."""
    block, target = COLOR_PAIRS[variation]
    return (7 * block + 3 * target) % 5 == 0


def variation_for(level: str, seed: int, held_out: bool) -> int:
    """Training demos name every colour in turn (direct) or draw a pairing left in (relational);
    held-out layouts draw any colour (direct) or a held-out pairing (relational)."""
    rng = np.random.default_rng([seed, 17])
    if level == "direct":
        return int(rng.integers(len(COLOR_NAMES))) if held_out else seed % len(COLOR_NAMES)
    pool = [v for v in range(len(COLOR_PAIRS)) if held_out_pair(v) == held_out]
    return pool[int(rng.integers(len(pool)))]


def collect_level(
    level: str, root: Path, demos: int, image_size: int, partners: int = 0, progress: bool = True
) -> list[str]:
    """The level's training demos under `root`, each layout with up to `partners` more demos of
    the same scene with another block (or target) named (resumable: demos already there are kept)."""
    task = LEVELS[level]
    paths = []
    for index in tqdm(range(demos), desc=f"{level}: demos", disable=not progress):
        result = collect_one(
            task,
            index,
            str(root),
            image_size,
            FRAME_EVERY,
            variation_for(level, index, False),
            partners=partners,
        )
        if result.path is None:
            raise RuntimeError(f"{task} demo {index}: the expert failed ({result.error})")
        paths += [result.path, *(result.partners or [])]
    if level == "relational":  # a partner may name a held-out pairing: it must not be trained on
        for path in paths:
            if held_out_pair(read_meta(path)["variation"]):
                shutil.rmtree(path)
        paths = [p for p in paths if Path(p).exists()]
    return paths


def score(agent, level: str, episodes: int, held_out: bool = True, progress: bool = True) -> dict:
    """The first action on `episodes` held-out layouts (or, `held_out` False, the first training
    layouts: what the policy fitted), against the expert's keyframe."""
    task = LEVELS[level]
    first_seed = EVAL_SEED_BASE if held_out else 0
    errors, named, on_block = [], [], []
    with TaskEnv(task, image_size=agent.config.model.image_size) as env:
        desc = f"{level}: {'held out' if held_out else 'training layouts'}"
        for i in tqdm(range(episodes), desc=desc, disable=not progress):
            seed = first_seed + i
            observation = env.reset(seed, variation_for(level, seed, held_out))
            instruction = env.instructions[i % len(env.instructions)]  # every phrasing in turn
            agent.reset()
            action, _ = agent.act(observation, instruction)
            position = np.asarray(action.position)
            errors.append(float(np.linalg.norm(position - env.task.goal)))
            blocks, goals = zip(*env.task.candidates())  # the named one first
            chosen = int(np.argmin([np.linalg.norm(position - goal) for goal in goals]))
            named.append(chosen == 0)
            on_block.append(blocks[chosen] == blocks[0])
    errors = np.asarray(errors)
    # a miss nearest the named keyframe is imprecision; one nearer another block's (or pairing's) is
    # the wrong choice; on the relational level, one nearer the named block's other side is the
    # wrong side of the right block
    result = {
        "episodes": episodes,
        "accuracy": round(float((errors <= HIT_RADIUS).mean()), 4),
        "median_error_m": round(float(np.median(errors)), 4),
        "hit_radius_m": HIT_RADIUS,
        "chose_named": round(float(np.mean(named)), 4),
    }
    if level == "relational":
        result["chose_named_block"] = round(float(np.mean(on_block)), 4)
    return result


def run_level(
    level: str,
    out: Path,
    config,
    demos: int,
    episodes: int,
    partners: int = 0,
    progress: bool = True,
    encoder=None,
    training_layouts: int = 0,
) -> dict:
    """Collect, train and score one level; `seconds` is the whole of it, wall clock. With
    `training_layouts`, the first that many training layouts are scored too ("training", outside
    `seconds`): a policy that misses those has not fitted the task, one that hits them only has
    not generalised."""
    from model.agent import Agent
    from model.train import train

    start = time.perf_counter()
    data = out / level / "demos"
    collected_demos = len(collect_level(level, data, demos, config.model.image_size, partners, progress))
    collected = time.perf_counter() - start
    run = out / level / "run"
    train(config, data, run, resume=True, progress=progress, encoder=encoder)
    trained = time.perf_counter() - start - collected
    agent = Agent.load(run / "checkpoint.pt", encoder=encoder)
    result = score(agent, level, episodes, progress=progress)
    seconds = round(time.perf_counter() - start, 1)
    if training_layouts:
        result["training"] = score(agent, level, min(training_layouts, demos), False, progress)
    return {
        **result,
        "task": LEVELS[level],
        "layouts": demos,
        "demos": collected_demos,
        "partners": partners,
        "steps": config.train.steps,
        "config": config.name,
        "text_encoder": agent.encoder.identity.name,
        "collect_seconds": round(collected, 1),
        "train_seconds": round(trained, 1),
        "seconds": seconds,
    }


def level_setup(level: str, config: str | None = None, demos: int | None = None, steps: int | None = None):
    """(config, layouts) a level trains with: its recipe on the shipped design, with `config` (a
    get_config spec, in place of the recipe's), `demos` or `steps` given instead where not None.
    The config reads every phrasing and checkpoints each quarter of its steps. ValueError on a
    bad spec, before any work."""
    from backend.evaluation.recipe import RECIPES
    from model.configs import get_config

    recipe = LEVEL_RECIPES[level]
    spec = config or f"{RECIPES['default'].stages[0].config}:{recipe.settings}"
    spec = get_config(f"{spec}:steps={steps or recipe.steps}").with_ablation("multi_lang")
    spec = replace(spec, train=replace(spec.train, checkpoint_every=max(50, spec.train.steps // 4)))
    return spec, demos or recipe.demos


def run(
    setups: dict[str, tuple],
    out: Path,
    episodes: int,
    partners: int = 0,
    progress: bool = True,
    training_layouts: int = 0,
) -> dict:
    """Each level of `setups` ({level: level_setup(...)}) collected, trained and scored in turn."""
    from model.text import load_text_encoder

    encoders = {}  # one per text encoder named: the levels usually share it
    report = {}
    for level, (config, demos) in setups.items():
        name = config.model.text_encoder
        if name not in encoders:
            encoders[name] = load_text_encoder(config.model)
        report[level] = run_level(
            level, out, config, demos, episodes, partners, progress, encoders[name], training_layouts
        )
    return report
