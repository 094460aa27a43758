"""Colour words (model/colors.py): a swap renames every colour word at once; phrasings name only their own colours."""

import re

import numpy as np
import pytest

from model.colors import ColorSwap
from sim.tasks import get_task

COLOR_TASKS = ("close_jar", "light_bulb_in", "push_buttons", "slide_block_to_color_target", "stack_blocks")


def test_a_swap_renames_every_colour_word_at_once():
    rgb = np.eye(3, dtype=np.float32)
    swap = ColorSwap({"maroon": "green", "green": "olive", "olive": "maroon"}, rgb, rgb[[1, 2, 0]])
    assert (
        swap.instruction("push the maroon button, then push the green button, then the olive one")
        == "push the green button, then push the olive button, then the maroon one"
    )
    assert swap.instruction("push the greenish maroons") == "push the greenish maroons"  # whole words only


@pytest.mark.parametrize("task", COLOR_TASKS)
def test_every_phrasing_names_only_its_own_colours(task):
    """So a swap renames exactly the colours the scene shows for that variation."""
    cls = get_task(task)
    pattern = re.compile(r"\b(" + "|".join(sorted(cls.colors, key=len, reverse=True)) + r")\b")
    count = cls.variation_count()
    for variation in sorted(set(np.linspace(0, count - 1, min(count, 200)).astype(int).tolist())):
        words = {w for w in cls.variation_words(variation) if isinstance(w, str)}
        for phrasing in cls.instructions(variation):
            found = set(pattern.findall(phrasing))
            assert found and found <= words, (phrasing, words)
