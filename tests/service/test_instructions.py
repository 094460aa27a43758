"""Task matching for typed instructions (task=auto): what it chose, how sure, and refusals."""

import pytest

from backend.service.instructions import TASK_WORDS, NoMatchingTaskError, match_instruction
from model.text import MiniLMTextEncoder
from sim.tasks import TASK_NAMES, get_task

pytestmark = pytest.mark.unit


@pytest.fixture(scope="module")
def minilm():
    return MiniLMTextEncoder()


def test_every_phrasing_of_every_task_has_a_word_that_names_it():
    for name in TASK_NAMES:
        task = get_task(name)
        for variation in range(task.variation_count()):
            for phrasing in [*task.instructions(variation), *task.paraphrased(variation)]:
                match = match_instruction(phrasing, task=name)
                assert set(match.shared_words) <= TASK_WORDS[name] and match.shared_words, phrasing


@pytest.mark.parametrize("use_encoder", [False, pytest.param(True, marks=pytest.mark.integration)])
@pytest.mark.parametrize(
    "instruction, task, variation_text",
    [
        ("make a stack of three red blocks", "stack_blocks", "stack 3 red blocks"),
        ("open the highest drawer", "open_drawer", "open the top drawer"),
        ("could you pull the top drawer open", "open_drawer", "open the top drawer"),
        ("put the lid on the green jar", "close_jar", "close the green jar"),
        ("take the steak off the grill", "meat_off_grill", "take the steak off the grill"),
    ],
)
def test_number_words_and_synonyms_are_understood(instruction, task, variation_text, use_encoder, request):
    encoder = request.getfixturevalue("minilm") if use_encoder else None
    match = match_instruction(instruction, encoder=encoder)
    assert (match.task, match.instruction) == (task, variation_text)
    assert match.method == ("words+encoder" if use_encoder else "words")
    assert (
        match.runner_up is not None and match.runner_up.task != task and match.runner_up.score < match.score
    )


@pytest.mark.integration
def test_a_shared_table_or_the_is_no_match_and_the_refusal_suggests(minilm):
    for encoder in (None, minilm):
        with pytest.raises(NoMatchingTaskError, match="did you mean: '"):
            match_instruction("make me a sandwich on the table", encoder=encoder)
    with pytest.raises(NoMatchingTaskError, match="names task turn_tap"):
        match_instruction("open the top drawer", task="turn_tap")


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
