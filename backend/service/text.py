"""What the service says of a typed instruction beside acting on it: words that mix scripts.

The text itself is checked and normalised where every caller passes (model/agent.py
`clean_instruction`: valid Unicode, no control characters, format characters removed, NFKC);
here a word whose letters come from more than one script (a Cyrillic "а" inside "drawer") is kept
but flagged, so the answer can say that it may only look like the word it resembles.
"""

from __future__ import annotations

import re
import unicodedata

WORD = re.compile(r"\w+")


def _script(character: str) -> str | None:
    """The script a letter is written in, by its Unicode name ("LATIN SMALL LETTER A" -> LATIN)."""
    if not character.isalpha():
        return None
    name = unicodedata.name(character, "")
    return name.split(" ")[0] if name else None


def mixed_script_words(text: str) -> list[str]:
    """The words of `text` whose letters come from more than one script (homoglyph look-alikes)."""
    mixed = []
    for word in WORD.findall(text):
        if len({s for s in map(_script, word) if s is not None}) > 1 and word not in mixed:
            mixed.append(word)
    return mixed


def text_warnings(text: str) -> list[str]:
    """What the answer says of a (clean) instruction: each word that mixes scripts."""
    return [
        f"the word {word!r} mixes {' and '.join(sorted({s for s in map(_script, word) if s}))} letters: "
        "it may only look like the word it resembles"
        for word in mixed_script_words(text)
    ]
