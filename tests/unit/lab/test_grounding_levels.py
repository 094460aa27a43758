"""The grounding levels' layouts (the relational level's held-out pairings never reach training)
and what each level trains by default."""

import numpy as np
import pytest

from backend.evaluation.recipe import RECIPES
from backend.lab.grounding_levels import LEVEL_RECIPES, held_out_pair, level_setup, variation_for
from sim.tasks.grounding import COLOR_PAIRS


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


def test_each_level_trains_its_recipe_on_the_shipped_design_unless_told_otherwise():
    shipped = RECIPES["default"].stages[0].config
    config, demos = level_setup("direct")
    recipe = LEVEL_RECIPES["direct"]
    assert config.name.startswith(f"{shipped}:{recipe.settings}") and config.name.endswith("-multi_lang")
    assert (config.train.lr, config.train.color_swap, config.train.steps, demos) == (0.01, 0.5, 1000, 120)
    assert config.train.checkpoint_every == 250  # a quarter of the steps: a killed run resumes
    relational, _ = level_setup("relational")
    assert relational.train.steps == LEVEL_RECIPES["relational"].steps and relational.train.lr != 0.01
    # a config given replaces the recipe's settings; demos and steps replace its own
    config, demos = level_setup("direct", "tiny", 3, 4)
    assert config.name.startswith("tiny") and (config.train.steps, demos) == (4, 3)
    assert config.train.color_swap == 0.0 and config.train.checkpoint_every == 50
    with pytest.raises(ValueError, match="nonsense"):
        level_setup("relational", "tiny:nonsense=1")
