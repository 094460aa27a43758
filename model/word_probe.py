"""Does a text encoder keep a word the same whatever sentence it is in? (`experact bench text`)

For each kind of word the tasks name (colour, drawer position, number, side, object), every word
is put into the same few phrasings, and its feature is read where its tokens are (the mean over
them, at the layer the agent reads). Over one kind and encoder the features are centred (the
mean over all its samples taken off), then:

- `same_word_cos`: the mean cosine between one word in two different phrasings;
- `other_word_cos`: the mean cosine between two different words in the same phrasing;
- `nearest_neighbour_accuracy`: how often a sample's nearest neighbour among the other
  phrasings' samples is the same word.

An encoder that reads words as words has same_word_cos well above other_word_cos and a nearest
neighbour that finds the word; one whose features follow the sentence has it the other way round.
"""

from __future__ import annotations

import itertools

import torch

from sim.objects import COLOR_NAMES

# "{}" is where the word goes; the phrasings of a kind share no other word that varies
WORD_KINDS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "colour": (
        COLOR_NAMES,
        (
            "push the {} button",
            "put the lid on the {} jar",
            "screw the bulb into the {} holder",
            "slide the block onto the {} target",
            "stack two {} blocks",
            "pick up the {} block",
            "the {} one",
            "go to the {} jar and close it",
        ),
    ),
    "drawer": (
        ("top", "middle", "bottom"),
        (
            "open the {} drawer",
            "slide the {} drawer open",
            "pull the {} drawer",
            "the {} one",
            "could you open the {} drawer",
            "put it in the {} drawer",
            "grip the {} handle",
            "the drawer at the {} should be open",
        ),
    ),
    "number": (
        ("1", "2", "3", "4"),
        (
            "stack {} red blocks",
            "place {} of the cubes on top of each other",
            "build a tower of {} blocks",
            "set {} cubes on each other",
            "I want {} blocks",
            "take {} of them",
            "{} blocks please",
            "use {} green cubes",
        ),
    ),
    "side": (
        ("left", "right"),
        (
            "turn the {} tap",
            "rotate the {} tap",
            "grasp the {} tap and turn it",
            "the {} one",
            "the tap on the {}",
            "push it to the {}",
            "move over to the {} side",
            "twist the {} handle",
        ),
    ),
    "object": (
        ("block", "jar", "bulb", "button", "drawer", "tap", "steak", "chicken", "lid", "holder"),
        (
            "pick up the {}",
            "look at the {} on the table",
            "move the {} a bit",
            "the {} is over there",
            "where is the {}",
            "push the {} gently",
            "touch the red {}",
            "put the {} away",
        ),
    ),
}


def word_features(encoder, word: str, phrasing: str) -> torch.Tensor:
    """The feature of `word` inside `phrasing` (its tokens' mean; every encoder here puts one start
    token first, so the word's tokens begin after the start token and the text before it)."""
    text = phrasing.format(word)
    before = phrasing[: phrasing.index("{}")].strip()
    start = 1 + (encoder.count_tokens(before) if before else 0)
    end = 1 + encoder.count_tokens((before + " " + word).strip())
    tokens, mask = encoder.encode([text], cache=False)
    if not (start < end and mask[0, end - 1]):
        raise ValueError(f"{word!r} in {text!r}: its tokens fall outside the instruction")
    return tokens[0, start:end].mean(dim=0)


def probe_kind(encoder, words: tuple[str, ...], phrasings: tuple[str, ...]) -> dict:
    features = torch.stack([torch.stack([word_features(encoder, w, p) for p in phrasings]) for w in words])
    features = features - features.reshape(-1, features.shape[-1]).mean(dim=0)  # centred over the kind
    unit = torch.nn.functional.normalize(features, dim=-1)  # (words, phrasings, width)
    n_words, n_phrasings = unit.shape[:2]
    same = [
        float(unit[w, a] @ unit[w, b])
        for w in range(n_words)
        for a, b in itertools.combinations(range(n_phrasings), 2)
    ]
    other = [
        float(unit[a, p] @ unit[b, p])
        for p in range(n_phrasings)
        for a, b in itertools.combinations(range(n_words), 2)
    ]
    flat = unit.reshape(n_words * n_phrasings, -1)
    similarity = flat @ flat.T
    phrasing_of = torch.arange(n_phrasings).repeat(n_words)
    word_of = torch.arange(n_words).repeat_interleave(n_phrasings)
    similarity[phrasing_of[:, None] == phrasing_of[None, :]] = -2.0  # only other phrasings compete
    nearest = similarity.argmax(dim=1)
    return {
        "same_word_cos": round(sum(same) / len(same), 4),
        "other_word_cos": round(sum(other) / len(other), 4),
        "nearest_neighbour_accuracy": round(float((word_of[nearest] == word_of).float().mean()), 4),
        "words": len(words),
        "phrasings": len(phrasings),
    }


def run(encoders: dict) -> dict:
    """The probe for every word kind on each of `encoders` (name -> a model/text.py encoder)."""
    report = {}
    for name, encoder in encoders.items():
        report[name] = {
            "identity": {k: v for k, v in encoder.identity.to_dict().items() if k != "probe"},
            "kinds": {
                kind: probe_kind(encoder, words, phrasings) for kind, (words, phrasings) in WORD_KINDS.items()
            },
        }
    return report
