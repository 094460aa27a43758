"""The tasks' words: every variation has its instructions and paraphrases; single-language is the first template."""

import re

import pytest

from sim.tasks import TASK_NAMES, get_task

VARIATION_COUNTS = {
    "open_drawer": 3,
    "meat_off_grill": 2,
    "slide_block_to_color_target": 4,
    "turn_tap": 2,
    "close_jar": 20,
    "stack_blocks": 60,
    "light_bulb_in": 20,
    "push_buttons": 50,
}


@pytest.mark.parametrize("task", TASK_NAMES)
def test_variations_and_instructions_are_complete(task):
    cls = get_task(task)
    assert cls.variation_count() == VARIATION_COUNTS[task]
    assert cls.templates, "no instruction templates"
    seen = set()
    for variation in range(cls.variation_count()):
        phrasings = cls.instructions(variation)
        assert len(phrasings) >= 1
        for text in phrasings:
            assert "%" not in text and text.strip() == text and text
        seen.add(phrasings[0])
    if task == "push_buttons":
        # As in RLBench, variations differ also in the buttons not pushed, which the instruction
        # does not name: "push the maroon button" is variation 0, 3, 6, ... (other distractors).
        scenes = {(cls.instructions(v)[0], cls.button_colors(v)) for v in range(cls.variation_count())}
        assert len(scenes) == cls.variation_count()
    else:
        assert len(seen) == cls.variation_count(), "two variations share a single-language instruction"
    with pytest.raises(ValueError):
        cls.instructions(cls.variation_count())


def test_single_language_instruction_is_first_template():
    cls = get_task("open_drawer")
    assert cls.instructions(0)[0] == re.sub("%s", "bottom", cls.templates[0])


@pytest.mark.parametrize("task", TASK_NAMES)
def test_each_task_has_three_paraphrases_that_no_template_says(task):
    cls = get_task(task)
    assert len(cls.paraphrases) >= 3
    for variation in range(cls.variation_count()):
        said = cls.paraphrased(variation)
        assert len(said) >= 3 and not set(said) & set(cls.instructions(variation))
        words = [str(w) for w in cls.variation_words(variation)]
        assert all(all(word in phrase for word in words) for phrase in said), said
