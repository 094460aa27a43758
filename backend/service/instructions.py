"""Which task and variation an instruction typed by a person asks for ("auto" on the Live page),
and how sure that is.

Words are normalised first (number words to digits, a few synonyms: "press" is "push", "cube"
is "block", "highest" is "top"). A task is a candidate only when the instruction has one of the
words that name it (TASK_WORDS: "drawer", "button", "jar"; never "table", "put" or a colour): a
shared "the" or "table" is not a match, and an instruction with none is refused with
suggestions. Among the candidates each variation scores its best phrasing by word overlap
(Jaccard) and, where the agent reads a pretrained text encoder, its task by the best cosine of
the sentence's mean-pooled features with the task's phrasings (half each: the encoder knows that
"pull the drawer open" is "open the drawer", the words tell "top" from "bottom" and 2 from 3). The answer names the match, its score, its
instruction text and the runner-up from another task.
"""

from __future__ import annotations

import re
import threading
from dataclasses import asdict, dataclass
from functools import lru_cache

import torch

from db import instruction_words
from sim.objects import COLOR_NAMES
from sim.tasks import TASK_NAMES, get_task
from sim.tasks.slide_block_to_color_target import TARGET_NAMES

NUMBER_WORDS = {
    "one": "1",
    "two": "2",
    "three": "3",
    "four": "4",
    "five": "5",
    "six": "6",
    "seven": "7",
    "eight": "8",
    "nine": "9",
    "ten": "10",
    "single": "1",
    "pair": "2",
    "couple": "2",
}
SYNONYMS = {
    "press": "push",
    "cube": "block",
    "cubes": "blocks",
    "highest": "top",
    "upper": "top",
    "uppermost": "top",
    "topmost": "top",
    "lowest": "bottom",
    "lower": "bottom",
    "bottommost": "bottom",
    "centre": "middle",
    "center": "middle",
    "faucet": "tap",
    "valve": "tap",
    "lightbulb": "bulb",
    "beef": "steak",
    "square": "target",
    "shut": "close",
    "seal": "close",
    "drawers": "drawer",
    "buttons": "button",
    "jars": "jar",
    "taps": "tap",
    "bulbs": "bulb",
}
# The words that name each task (after SYNONYMS); every phrasing of a task has one of them
# (tests/unit/service/test_instructions.py keeps it so).
TASK_WORDS = {
    "open_drawer": {"drawer", "handle"},
    "meat_off_grill": {"grill", "chicken", "steak", "meat"},
    "slide_block_to_color_target": {"slide", "target", "nudge", "block"},
    "turn_tap": {"tap"},
    "close_jar": {"jar", "lid", "cap"},
    "stack_blocks": {"stack", "pile", "tower", "blocks"},
    "light_bulb_in": {"bulb", "lamp", "holder"},
    "push_buttons": {"button"},
}
SUGGESTIONS = 3
COLOR_WORDS = frozenset(COLOR_NAMES) | frozenset(TARGET_NAMES)  # RLBench's 20 and the slide targets' (pink)
# What a match score is, for the pages and the answer: one sentence.
SCORE_MEANING = {
    "words": "the share of words the instruction and the variation's closest phrasing have in common (Jaccard): "
    "1 is the same words, 0 none",
    "words+encoder": "half the share of words the instruction and the variation's closest phrasing have in common "
    "(Jaccard), half how alike the sentence is to the task's phrasings (cosine of the text "
    "encoder's features): 1 is the same sentence",
}


class NoMatchingTaskError(ValueError):
    """No task is named; `suggestions`: phrasings of the nearest tasks, for the page to offer."""

    def __init__(self, message: str, suggestions: tuple[str, ...] = ()):
        super().__init__(message)
        self.suggestions = suggestions


@dataclass(frozen=True)
class Candidate:
    task: str
    variation: int
    instruction: str  # the variation's own first phrasing: what the episode will be scored on
    score: float


@dataclass(frozen=True)
class Match(Candidate):
    runner_up: Candidate | None
    method: str  # "words" or "words+encoder"
    shared_words: tuple[str, ...]  # the words of TASK_WORDS that made the task a candidate

    def to_dict(self) -> dict:
        return asdict(self)


def normalised_words(text: str) -> list[str]:
    words = re.sub(r"(\d+)", r" \1 ", text.lower())
    return [SYNONYMS.get(w, NUMBER_WORDS.get(w, w)) for w in instruction_words(words)]


@lru_cache(maxsize=1)
def _phrasings() -> list[tuple[str, int, str, frozenset[str]]]:
    rows = []
    for name in TASK_NAMES:
        task = get_task(name)
        for variation in range(task.variation_count()):
            for phrasing in dict.fromkeys([*task.instructions(variation), *task.paraphrased(variation)]):
                rows.append((name, variation, phrasing, frozenset(normalised_words(phrasing))))
    return rows


@lru_cache(maxsize=1)
def variation_words() -> dict[str, dict[int, frozenset[str]]]:
    """Per task and variation, the words that name it (colours, counts, drawers, sides, meats: the
    values that fill its templates), normalised."""
    return {
        name: {
            v: frozenset(
                w for value in get_task(name).variation_words(v) for w in normalised_words(str(value))
            )
            for v in range(get_task(name).variation_count())
        }
        for name in TASK_NAMES
    }


def naming_words() -> frozenset[str]:
    """Every word that names some variation of some task."""
    return frozenset(
        w for by_variation in variation_words().values() for words in by_variation.values() for w in words
    )


def _kind(word: str) -> str:
    """What a naming word names: a colour, a count, or (a drawer, a side, a meat) its own tasks' thing."""
    if word in COLOR_WORDS:
        return "colour"
    if word.isdigit():
        return "count"
    return "+".join(name for name in TASK_NAMES if any(word in v for v in variation_words()[name].values()))


def _kinds(task: str) -> set[str]:
    return {_kind(w) for words in variation_words()[task].values() for w in words}


def unmet_words(instruction: str, task: str, variation: int) -> list[str]:
    """Where the instruction and the variation run disagree on what they name (a colour, a count, a
    drawer, a side): each word the instruction names that the variation lacks (and whether any
    variation of the task has it), and each the variation names that the instruction does not ask
    for. The honest side of a match: said before the episode runs, kept with it."""
    kinds = _kinds(task)  # "on top of the jar" names no drawer: only words of the task's own kinds count
    asked = [
        w for w in dict.fromkeys(normalised_words(instruction)) if w in naming_words() and _kind(w) in kinds
    ]
    own = variation_words()[task][variation]
    text = get_task(task).instructions(variation)[0]
    notes = []
    for word in asked:
        if word not in own:
            anywhere = any(word in v for v in variation_words()[task].values())
            notes.append(
                f"the instruction names {word!r}, which {task} variation {variation} ({text!r}) does not "
                "have" + ("" if anywhere else f"; no {task} variation has it")
            )
    if asked:  # an instruction that names nothing leaves the choice to the variation: nothing to warn
        for word in sorted(own - set(asked)):
            notes.append(
                f"{task} variation {variation} ({text!r}) also names {word!r}, which the instruction does "
                "not ask for"
            )
    return notes


@lru_cache(maxsize=1)
def _task_phrasings() -> list[tuple[str, str]]:
    """Each task's phrasings of its first variation: what the encoder compares a sentence with."""
    task_rows = []
    for name in TASK_NAMES:
        task = get_task(name)
        for phrasing in dict.fromkeys([*task.instructions(0), *task.paraphrased(0)]):
            task_rows.append((name, phrasing))
    return task_rows


def sentence_features(encoder, texts: list[str]) -> torch.Tensor:
    """Mean-pooled, unit-length features of each text (sentence-transformers' pooling for MiniLM)."""
    tokens, mask = encoder.encode(texts, cache=False)
    weights = mask.unsqueeze(-1).to(tokens.dtype)
    pooled = (tokens * weights).sum(dim=1) / weights.sum(dim=1).clamp(min=1.0)
    return torch.nn.functional.normalize(pooled, dim=-1)


_TASK_FEATURES: dict[str, torch.Tensor] = {}  # encoder fingerprint -> features of _task_phrasings()
_TASK_FEATURES_LOCK = threading.Lock()


def task_phrasing_features(encoder) -> torch.Tensor:
    """The tasks' phrasings' sentence features under `encoder`, computed once per encoder."""
    key = encoder.identity.fingerprint
    with _TASK_FEATURES_LOCK:
        if key not in _TASK_FEATURES:
            _TASK_FEATURES[key] = sentence_features(encoder, [text for _, text in _task_phrasings()])
        return _TASK_FEATURES[key]


def warm(encoder) -> None:
    """Compute the phrasings' sentence features now (the service does this at start, off the request path)."""
    if encoder is not None and encoder.identity.pretrained:
        task_phrasing_features(encoder)


def match_instruction(instruction: str, task: str | None = None, encoder=None) -> Match:
    """The (task, variation) an instruction asks for, optionally within one task. `encoder`: the
    agent's text encoder; used for similarity only when pretrained (a random tower's cosine says
    nothing about meaning)."""
    words = frozenset(normalised_words(instruction))
    shared = {name: words & TASK_WORDS[name] for name in TASK_NAMES}
    allowed = {name for name in TASK_NAMES if shared[name] and (task is None or name == task)}
    if task is not None and task not in TASK_NAMES:
        raise NoMatchingTaskError(f"unknown task {task!r}")
    use_encoder = encoder is not None and encoder.identity.pretrained
    rows = _phrasings()
    task_cosine: dict[str, float] = {}
    if use_encoder:
        cosines = (task_phrasing_features(encoder) @ sentence_features(encoder, [instruction])[0]).tolist()
        for (name, _), cosine in zip(_task_phrasings(), cosines):
            task_cosine[name] = max(task_cosine.get(name, 0.0), cosine)
    best: dict[tuple[str, int], Candidate] = {}
    for name, variation, _phrasing, phrasing_words in rows:
        if task is not None and name != task:
            continue
        overlap = len(words & phrasing_words) / max(1, len(words | phrasing_words))
        score = 0.5 * overlap + 0.5 * task_cosine[name] if use_encoder else overlap
        key = (name, variation)
        if key not in best or score > best[key].score:
            best[key] = Candidate(name, variation, get_task(name).instructions(variation)[0], round(score, 4))
    ranked = sorted(best.values(), key=lambda c: (-c.score, TASK_NAMES.index(c.task), c.variation))
    chosen = next((c for c in ranked if c.task in allowed), None)
    if chosen is None:
        suggestions = []
        for candidate in ranked:
            if candidate.task not in {s.task for s in suggestions}:
                suggestions.append(candidate)
            if len(suggestions) == SUGGESTIONS:
                break
        what = f"task {task} (its words: {', '.join(sorted(TASK_WORDS[task]))})" if task else "a task"
        raise NoMatchingTaskError(
            f"no word of {instruction[:80]!r} names {what}; a shared 'the' or 'table' is not a match; "
            f"did you mean: " + "; ".join(f"'{s.instruction}'" for s in suggestions),
            tuple(s.instruction for s in suggestions),
        )
    runner_up = next((c for c in ranked if c.task != chosen.task), None)
    return Match(
        chosen.task,
        chosen.variation,
        chosen.instruction,
        chosen.score,
        runner_up,
        "words+encoder" if use_encoder else "words",
        tuple(sorted(shared[chosen.task])),
    )
