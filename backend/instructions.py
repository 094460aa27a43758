"""Which task and variation an instruction typed by a person asks for ("auto" on the Live page)."""

from __future__ import annotations

from functools import lru_cache

from db import instruction_words
from sim.tasks import TASK_NAMES, get_task


class NoMatchingTaskError(ValueError):
    pass


@lru_cache(maxsize=1)
def _phrasings() -> list[tuple[str, int, frozenset[str]]]:
    rows = []
    for name in TASK_NAMES:
        task = get_task(name)
        for variation in range(task.variation_count()):
            for phrasing in task.instructions(variation):
                rows.append((name, variation, frozenset(instruction_words(phrasing))))
    return rows


def match_instruction(instruction: str, task: str | None = None) -> tuple[str, int, float]:
    """The (task, variation) whose phrasings share the most words with `instruction`
    (Jaccard overlap of content words), optionally within one task; ties go to the first."""
    words = frozenset(instruction_words(instruction))
    best = None
    for name, variation, phrasing in _phrasings():
        if task is not None and name != task:
            continue
        score = len(words & phrasing) / max(1, len(words | phrasing))
        if best is None or score > best[2]:
            best = (name, variation, score)
    if best is None or best[2] == 0.0:
        raise NoMatchingTaskError(f"no task's instructions share a word with {instruction[:80]!r}; "
                                  f"name a task, or use words of its instructions (GET /tasks)")
    return best
