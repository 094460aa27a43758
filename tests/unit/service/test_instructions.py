"""Task matching for typed instructions (task=auto): what it chose, how sure, and refusals."""

import pytest

from backend.service.instructions import TASK_WORDS, match_instruction
from sim.tasks import TASK_NAMES, get_task
from tests.support.instructions import UNDERSTOOD, assert_understood


def test_every_phrasing_of_every_task_has_a_word_that_names_it():
    for name in TASK_NAMES:
        task = get_task(name)
        for variation in range(task.variation_count()):
            for phrasing in [*task.instructions(variation), *task.paraphrased(variation)]:
                match = match_instruction(phrasing, task=name)
                assert set(match.shared_words) <= TASK_WORDS[name] and match.shared_words, phrasing


@pytest.mark.parametrize("instruction, task, variation_text", UNDERSTOOD)
def test_number_words_and_synonyms_are_understood(instruction, task, variation_text):
    assert_understood(match_instruction(instruction), task, variation_text, "words")


def test_press_is_push_and_the_match_says_which_variation_it_took():
    match = match_instruction("press the blue button")
    assert match.task == "push_buttons" and "blue button" in match.instruction and 0 < match.score <= 1


def test_a_variation_that_lacks_what_the_instruction_names_is_said_before_it_runs():
    from backend.service.instructions import unmet_words

    red = match_instruction("hit the red button")
    notes = unmet_words("hit the red button", red.task, red.variation)
    assert red.task == "push_buttons" and any(
        "names 'red'" in n and "no push_buttons variation has it" in n for n in notes
    )
    blue = match_instruction("press the blue button")
    notes = unmet_words("press the blue button", blue.task, blue.variation)
    assert any("also names 'maroon'" in n for n in notes)  # every push_buttons variation presses maroon first
    drawer = match_instruction("open the top drawer")
    assert unmet_words("open the top drawer", drawer.task, drawer.variation) == []
    assert unmet_words("open the drawer", "open_drawer", 1) == []  # nothing named: the variation's choice
    assert any("names 'top'" in n for n in unmet_words("open the top drawer", "open_drawer", 0))
    assert unmet_words("put the lid on top of the red jar", "close_jar", 0) == []  # "top" names no jar
