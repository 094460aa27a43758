"""Word attribution: which words of an instruction drive the skill code and the action.

For one observation, each word is left out, and each word of a known kind (a colour, a
number, a drawer position, a side, a meat) is swapped for another of its kind; every variant
goes through the agent as a fresh one-observation episode, and we report its code and how
far its action is from the original instruction's. Co-occurrence counts (the word clouds)
say which words come *with* a code; this says which words *make* it.
"""

from __future__ import annotations

import re

from model.agent import Agent, action_delta
from sim.objects import COLORS

WORD_KINDS: dict[str, tuple[str, ...]] = {
    "colour": tuple(COLORS),
    "number": ("two", "three", "four", "2", "3", "4"),
    "position": ("bottom", "middle", "top"),
    "side": ("left", "right"),
    "meat": ("chicken", "steak"),
}
TOKEN = re.compile(r"[A-Za-z0-9']+")


def kind_of(word: str) -> str | None:
    return next((kind for kind, words in WORD_KINDS.items() if word.lower() in words), None)


def _substitute(instruction: str, span: tuple[int, int], replacement: str) -> str:
    text = instruction[: span[0]] + replacement + instruction[span[1] :]
    return " ".join(text.split())


def variants(instruction: str) -> list[dict]:
    """Each word dropped, and each word of a known kind swapped for the next of its kind."""
    rows = []
    for match in TOKEN.finditer(instruction):
        word = match.group(0)
        dropped = _substitute(instruction, match.span(), "")
        if dropped:
            rows.append({"word": word, "change": "dropped", "instruction": dropped})
        kind = kind_of(word)
        if kind is not None:
            options = WORD_KINDS[kind]
            other = options[(options.index(word.lower()) + 1) % len(options)]
            rows.append(
                {
                    "word": word,
                    "change": f"swapped for {other}",
                    "kind": kind,
                    "instruction": _substitute(instruction, match.span(), other),
                }
            )
    return rows


def attribute(agent: Agent, observation, instruction: str, extra: list[dict] = ()) -> dict:
    """The original's code and action, then every variant's (`variants` and the `extra` ones, each
    with "word", "change" and "instruction"), with its change from the original.

    Every variant sees the same history (the agent's, which is left as it was): a fresh agent
    makes each variant a one-observation episode, a replayed one probes a later step."""

    def act(text: str):
        with agent.probing():
            return agent.act(observation, text)

    action, trace = act(instruction)
    rows = []
    own = variants(instruction)
    seen = {variant["instruction"] for variant in own}
    for variant in [*own, *(v for v in extra if v["instruction"] not in seen)]:  # no variant twice
        other, other_trace = act(variant["instruction"])
        rows.append(
            {
                **variant,
                "code": other_trace.code,
                "code_changed": other_trace.code != trace.code,
                "action": other.to_dict(),
                **action_delta(action, other),
            }
        )
    return {"instruction": instruction, "code": trace.code, "action": action.to_dict(), "variants": rows}
