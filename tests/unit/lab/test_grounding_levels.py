"""The grounding levels' layouts: the relational level's held-out pairings never reach training."""

import numpy as np

from backend.lab.grounding_levels import held_out_pair, variation_for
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
