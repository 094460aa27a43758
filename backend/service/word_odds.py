"""How specific a word is to a skill code: the weighted log-odds ratio with an informative
Dirichlet prior (Monroe, Colaresi and Quinn 2008, "Fightin' Words", eq. 22), of the word in the
code's instructions against all other codes' instructions, as a z-score.

Raw counts put the words every instruction has ("button", "block", "top") on top of every code;
the z-score puts there the words a code uses more than the rest of the log does, with the whole
log's word frequencies as the prior so that a word seen twice is not called specific. Written
here (a dozen lines of the paper's formula over the log's counts): the one package on PyPI,
fightin-words 1.0.5 (2019), works on raw texts through its own vectoriser.
"""

from __future__ import annotations

import math

PRIOR_STRENGTH = 100.0  # alpha_0: the prior counts, spread over the words by their share of the log


def log_odds_z(
    counts: dict[int, dict[str, int]], prior_strength: float = PRIOR_STRENGTH
) -> dict[int, dict[str, float]]:
    """counts: code -> word -> uses. Returns code -> word -> z (positive: more this code's)."""
    totals: dict[str, int] = {}
    for words in counts.values():
        for word, n in words.items():
            totals[word] = totals.get(word, 0) + n
    grand = sum(totals.values())
    if not grand:
        return {code: {} for code in counts}
    alpha = {word: prior_strength * n / grand for word, n in totals.items()}
    out: dict[int, dict[str, float]] = {}
    for code, words in counts.items():
        n_code = sum(words.values())
        n_rest = grand - n_code
        scores = {}
        for word, a in alpha.items():
            y_code = words.get(word, 0)
            y_rest = totals[word] - y_code
            delta = math.log((y_code + a) / (n_code + prior_strength - y_code - a)) - math.log(
                (y_rest + a) / (n_rest + prior_strength - y_rest - a)
            )
            variance = 1.0 / (y_code + a) + 1.0 / (y_rest + a)
            scores[word] = delta / math.sqrt(variance)
        out[code] = scores
    return out


def specific_words(
    counts: dict[int, dict[str, int]], code: int, limit: int | None = None
) -> list[tuple[str, float]]:
    """The code's words with z > 0, most specific first (only words the code used)."""
    scores = log_odds_z(counts).get(code, {})
    used = counts.get(code, {})
    ranked = sorted(
        ((w, z) for w, z in scores.items() if z > 0 and used.get(w)), key=lambda kv: (-kv[1], kv[0])
    )
    return ranked[:limit] if limit else ranked
