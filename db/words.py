"""Words of an instruction, as counted per skill code and drawn in word clouds."""

import re

from wordcloud import STOPWORDS

# Letters/digits, optionally joined by apostrophes, so contractions ("don't") match the stop-word list.
_WORD = re.compile(r"[^\W_]+(?:'[^\W_]+)*")


def instruction_words(text: str) -> list[str]:
    """Lower-cased words of `text` without punctuation or stop words; order and repeats kept."""
    text = text.lower().replace("\u2019", "'")
    return [w.replace("'", "") for w in _WORD.findall(text) if w not in STOPWORDS]
