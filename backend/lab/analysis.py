"""`experact analyze`: do the skill codes mean something? Measured against what the simulator
knows: the task, the variation and the expert's phase of every demo step.

Each keyframe transition of the demos gets the code the agent's top level gives it (no
augmentation, first phrasing); then per label kind: normalised mutual information and purity
of code vs label, each beside a chance baseline (the same codes shuffled over the
transitions), and code x label heatmaps. Beside them, the baselines that could explain codes
without meaning: the keyframe index alone (a clock: codes that only count steps score high
against phase too), so I(code; phase | step) with codes shuffled within each step as its
baseline; and the information the instruction's words carry about the code against the same
instructions shuffled within each task (words that only name the task). A one-line verdict says
which explains the codes. With a second checkpoint (another training seed), how stable the
codes are: the NMI of the two runs' codes on the same transitions (beside its shuffled baseline),
and the code-to-word mapping, codes matched one to one (Hungarian) by the overlap of their top
instruction words.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from sklearn.metrics import mutual_info_score, normalized_mutual_info_score

from backend.evaluation.figures import heatmap_png
from db import instruction_words
from model.agent import Agent
from model.checkpoint import load_checkpoint
from model.config import Config
from model.dataset import DemoDataset
from model.skill import codebook_stats
from model.train import evaluate
from sim.files import file_sha256

LABELS = ("task", "variation", "phase", "step")  # step: the keyframe index, a clock
CHANCE_REPEATS = 20
TOP_WORDS = 5


def nmi(codes, labels) -> float:
    return float(normalized_mutual_info_score(labels, codes))


def purity(codes, labels) -> float:
    """The share of items whose label is the most common one of their code."""
    by_code: dict = {}
    for code, label in zip(codes, labels):
        by_code.setdefault(code, Counter())[label] += 1
    return sum(c.most_common(1)[0][1] for c in by_code.values()) / max(1, len(codes))


def chance(metric, codes, labels, seed: int = 0, repeats: int = CHANCE_REPEATS) -> float:
    """The metric of the same codes shuffled over the items: what no meaning at all scores."""
    rng = np.random.default_rng(seed)
    codes = np.asarray(codes)
    return float(np.mean([metric(rng.permutation(codes), labels) for _ in range(repeats)]))


def shuffled_within(values, groups, rng: np.random.Generator) -> np.ndarray:
    """`values` permuted among the items of each group only (what a group alone would explain)."""
    values, groups = np.asarray(values, dtype=object), np.asarray(groups, dtype=object)
    out = values.copy()
    for group in set(groups.tolist()):
        where = np.flatnonzero(groups == group)
        out[where] = values[rng.permutation(where)]
    return out


def conditional_mi(codes, labels, given) -> float:
    """I(code; label | given) in nats: what the code says about the label beyond `given`."""
    codes, labels, given = (np.asarray(x, dtype=object) for x in (codes, labels, given))
    total = 0.0
    for value in set(given.tolist()):
        where = given == value
        total += where.mean() * mutual_info_score(labels[where].astype(str), codes[where].astype(str))
    return float(total)


def word_information(codes, instructions) -> float:
    """Sum over words of I(code; the word is in the instruction), in nats."""
    codes = [str(c) for c in codes]
    word_sets = [set(instruction_words(text)) for text in instructions]
    vocabulary = sorted(set().union(*word_sets)) if word_sets else []
    return float(sum(mutual_info_score(codes, [word in words for words in word_sets]) for word in vocabulary))


def baselines(rows: list[dict], seed: int = 0, repeats: int = CHANCE_REPEATS) -> dict:
    """The clock and the task as explanations of the codes, each against its shuffled baseline."""
    rng = np.random.default_rng(seed)
    codes = [r["code"] for r in rows]
    phase, step, task = ([r[k] for r in rows] for k in ("phase", "step", "task"))
    instructions = [r["instruction"] for r in rows]
    cmi = conditional_mi(codes, phase, step)
    cmi_chance = float(
        np.mean([conditional_mi(shuffled_within(codes, step, rng), phase, step) for _ in range(repeats)])
    )
    words = word_information(codes, instructions)
    words_chance = float(
        np.mean([word_information(codes, shuffled_within(instructions, task, rng)) for _ in range(repeats)])
    )
    return {
        "phase_given_step_cmi": cmi,
        "phase_given_step_cmi_chance": cmi_chance,
        "word_information": words,
        "word_information_task_shuffled": words_chance,
    }


def verdict(alignment: dict, extra: dict) -> str:
    """One line: what explains these codes best, said plainly when it is not meaning."""
    phase, step = alignment["phase"]["nmi"], alignment["step"]["nmi"]
    beyond_clock = extra["phase_given_step_cmi"] > 2 * extra["phase_given_step_cmi_chance"] + 0.01
    beyond_task = extra["word_information"] > 1.1 * extra["word_information_task_shuffled"] + 0.01
    parts = []
    if step >= phase:
        parts.append(
            "codes here follow the step index more than the phase (a clock)"
            + (", though they say something about the phase beyond it" if beyond_clock else "")
        )
    elif beyond_clock:
        parts.append("codes say something about the phase beyond the step index")
    else:
        parts.append("codes follow the phase, but barely beyond what the step index gives")
    parts.append(
        "the words say more about the code than the task alone does"
        if beyond_task
        else "the words say no more about the code than the task they name"
    )
    return "; ".join(parts)


def transition_codes(agent: Agent, dataset: DemoDataset) -> list[dict]:
    """One row per keyframe transition: its code and what the simulator knows of it."""
    if not agent.config.model.use_skill:
        raise ValueError(f"{agent.config.name} has no skill level: there are no codes to analyse")
    config = replace(agent.config, train=replace(agent.config.train, multi_language=False))
    codes = evaluate(agent.net, dataset, config, agent.encoder)["codes"]
    rows = []
    for transition, code in zip(dataset.transitions, codes):
        demo = dataset.demos[transition.demo]
        rows.append(
            {
                "code": int(code),
                "task": demo.task,
                "variation": f"{demo.task}/{demo.meta['variation']}",
                "phase": demo.steps[transition.target]["phase"],
                "step": transition.timestep,
                "instruction": demo.meta["instructions"][0],
            }
        )
    return rows


def top_words(rows: list[dict], limit: int = TOP_WORDS) -> dict[int, list[str]]:
    counts: dict[int, Counter] = {}
    for row in rows:
        counts.setdefault(row["code"], Counter()).update(instruction_words(row["instruction"]))
    return {
        code: [w for w, _ in sorted(c.items(), key=lambda kv: (-kv[1], kv[0]))[:limit]]
        for code, c in sorted(counts.items())
    }


def word_stability(words_a: dict[int, list[str]], words_b: dict[int, list[str]]) -> dict:
    """Match the codes of two runs one to one by the Jaccard overlap of their top words."""
    codes_a, codes_b = list(words_a), list(words_b)
    if not codes_a or not codes_b:
        return {"mean_overlap": 0.0, "pairs": []}
    overlap = np.array(
        [
            [
                len(set(words_a[a]) & set(words_b[b])) / max(1, len(set(words_a[a]) | set(words_b[b])))
                for b in codes_b
            ]
            for a in codes_a
        ]
    )
    rows, cols = linear_sum_assignment(-overlap)
    pairs = [
        {"code_a": codes_a[r], "code_b": codes_b[c], "overlap": float(overlap[r, c])}
        for r, c in zip(rows, cols)
    ]
    return {"mean_overlap": float(np.mean([p["overlap"] for p in pairs])), "pairs": pairs}


def _table(rows: list[dict], label: str) -> tuple[list[str], list[int], np.ndarray]:
    labels = sorted({r[label] for r in rows})
    codes = sorted({r["code"] for r in rows})
    table = np.zeros((len(labels), len(codes)), dtype=int)
    for r in rows:
        table[labels.index(r[label]), codes.index(r["code"])] += 1
    return labels, codes, table


def analyze(
    checkpoint: str | Path, data: str | Path, out: str | Path, compare: str | Path | None = None
) -> dict:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    agent = Agent.load(checkpoint)
    dataset = DemoDataset(data, demo_augmentation=False)
    rows = transition_codes(agent, dataset)
    codes = [r["code"] for r in rows]
    stats = codebook_stats(torch.as_tensor(codes))
    report = {
        "checkpoint": str(checkpoint),
        "checkpoint_sha256": file_sha256(checkpoint),
        "data": str(data),
        "transitions": len(rows),
        "codebook_size": agent.codebook_size,
        "codes_in_use": int(stats["usage"]),
        "perplexity": float(stats["perplexity"]),
        "alignment": {},
        "top_words": top_words(rows),
        "images": {},
    }
    for label in LABELS:
        labels = [r[label] for r in rows]
        report["alignment"][label] = {
            "nmi": nmi(codes, labels),
            "nmi_chance": chance(nmi, codes, labels),
            "purity": purity(codes, labels),
            "purity_chance": chance(purity, codes, labels),
            "classes": len(set(labels)),
        }
    report["baselines"] = baselines(rows)
    report["verdict"] = verdict(report["alignment"], report["baselines"])
    # the headline figures, each beside its shuffled baseline
    for label in ("step", "phase", "task"):
        row = report["alignment"][label]
        report[f"nmi_code_{label}"] = {"value": row["nmi"], "shuffled": row["nmi_chance"]}
    report["cmi_code_phase_given_step"] = {
        "value": report["baselines"]["phase_given_step_cmi"],
        "shuffled": report["baselines"]["phase_given_step_cmi_chance"],
    }
    for label in ("phase", "task"):
        names, used, table = _table(rows, label)
        path = out / f"code_x_{label}.png"
        path.write_bytes(
            heatmap_png(table, names, [str(c) for c in used], f"{label} x skill code", "skill code")
        )
        report["images"][label] = str(path)
    if compare is not None:
        other_model = Config.from_dict(load_checkpoint(compare)["config"]).model
        # the same encoder saves building a second, unless the other model reads another encoder
        same = other_model.text_encoder == agent.config.model.text_encoder
        other_agent = Agent.load(compare, encoder=agent.encoder if same else None)
        other = transition_codes(other_agent, dataset)
        # the same transitions coded by both runs: do they cut them up alike (whatever the code numbers)?
        other_codes = [r["code"] for r in other]
        report["stability"] = {
            "compare": str(compare),
            **word_stability(report["top_words"], top_words(other)),
            "nmi_between_runs": {
                "value": nmi(codes, other_codes),
                "shuffled": chance(nmi, codes, other_codes),
            },
        }
    return report


def to_markdown(report: dict) -> str:
    lines = [
        f"{report['codes_in_use']} of {report['codebook_size']} codes in use over {report['transitions']} "
        f"demo transitions, perplexity {report['perplexity']:.2f}",
        "",
        "| code vs | classes | NMI | NMI (shuffled) | purity | purity (shuffled) |",
        "|---|---|---|---|---|---|",
    ]
    for label, row in report["alignment"].items():
        lines.append(
            f"| {label} | {row['classes']} | {row['nmi']:.3f} | {row['nmi_chance']:.3f} | "
            f"{row['purity']:.3f} | {row['purity_chance']:.3f} |"
        )
    extra = report["baselines"]
    lines += [
        "",
        f"I(code; phase | step) = {extra['phase_given_step_cmi']:.3f} nats (codes shuffled within each "
        f"step: {extra['phase_given_step_cmi_chance']:.3f}); information of the words about the code "
        f"{extra['word_information']:.3f} nats (instructions shuffled within each task: "
        f"{extra['word_information_task_shuffled']:.3f})",
        "",
        f"Verdict: {report['verdict']}.",
    ]
    if "stability" in report:
        lines += [
            "",
            f"code-to-word stability against {report['stability']['compare']}: mean top-{TOP_WORDS} "
            f"word overlap of matched codes {report['stability']['mean_overlap']:.2f}; NMI of the two "
            f"runs' codes on the same transitions {report['stability']['nmi_between_runs']['value']:.3f} "
            f"(shuffled {report['stability']['nmi_between_runs']['shuffled']:.3f})",
        ]
    return "\n".join(lines)
