"""Keyframe actions (sim/actions.py): malformed ones are refused before any motion."""

import numpy as np
import pytest

from sim.actions import Action, InvalidActionError


@pytest.mark.parametrize(
    "position, quaternion",
    [
        ((np.nan, 0.0, 1.0), (0, 0, 0, 1)),
        ((0.1, 0.0, 1.0), (0, 0, 0, 0)),
        ((0.1, 0.0), (0, 0, 0, 1)),
        ((0.1, 0.0, np.inf), (0, 0, 0, 1)),
    ],
)
def test_malformed_actions_are_rejected(position, quaternion):
    with pytest.raises(InvalidActionError):
        Action.make(position, quaternion, True)
