"""Task matching with the MiniLM encoder beside the words, and the refusal that suggests."""

import pytest

from backend.service.instructions import NoMatchingTaskError, match_instruction
from tests.support.instructions import UNDERSTOOD, assert_understood


@pytest.mark.parametrize("instruction, task, variation_text", UNDERSTOOD)
def test_number_words_and_synonyms_are_understood_with_the_encoder(instruction, task, variation_text, minilm):
    assert_understood(match_instruction(instruction, encoder=minilm), task, variation_text, "words+encoder")


def test_a_shared_table_or_the_is_no_match_and_the_refusal_suggests(minilm):
    for encoder in (None, minilm):
        with pytest.raises(NoMatchingTaskError, match="did you mean: '"):
            match_instruction("make me a sandwich on the table", encoder=encoder)
    with pytest.raises(NoMatchingTaskError, match="names task turn_tap"):
        match_instruction("open the top drawer", task="turn_tap")
