"""`experact analyze`: do the skill codes mean something? Measured against what the simulator
knows: the task, the variation and the expert's phase of every demo step.

Each keyframe transition of the demos gets the code the agent's top level gives it (no
augmentation, first phrasing); then per label kind: normalised mutual information and purity
of code vs label, each beside a chance baseline (the same codes shuffled over the
transitions), and code x label heatmaps. With a second checkpoint (another training seed),
how stable the code-to-word mapping is: codes are matched one to one (Hungarian) by the
overlap of their top instruction words.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from sklearn.metrics import normalized_mutual_info_score

from backend.figures import heatmap_png
from db import instruction_words
from model.agent import Agent
from model.checkpoint import load_checkpoint
from model.config import Config
from model.dataset import DemoDataset
from model.skill import codebook_stats
from model.train import evaluate

LABELS = ("task", "variation", "phase")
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


def transition_codes(agent: Agent, dataset: DemoDataset) -> list[dict]:
    """One row per keyframe transition: its code and what the simulator knows of it."""
    if not agent.config.model.use_skill:
        raise ValueError(f"{agent.config.name} has no skill level: there are no codes to analyse")
    config = replace(agent.config, train=replace(agent.config.train, multi_language=False))
    codes = evaluate(agent.net, dataset, config, agent.encoder)["codes"]
    rows = []
    for transition, code in zip(dataset.transitions, codes):
        demo = dataset.demos[transition.demo]
        rows.append({"code": int(code), "task": demo.task, "variation": f"{demo.task}/{demo.meta['variation']}",
                     "phase": demo.steps[transition.target]["phase"], "instruction": demo.meta["instructions"][0]})
    return rows


def top_words(rows: list[dict], limit: int = TOP_WORDS) -> dict[int, list[str]]:
    counts: dict[int, Counter] = {}
    for row in rows:
        counts.setdefault(row["code"], Counter()).update(instruction_words(row["instruction"]))
    return {code: [w for w, _ in sorted(c.items(), key=lambda kv: (-kv[1], kv[0]))[:limit]]
            for code, c in sorted(counts.items())}


def word_stability(words_a: dict[int, list[str]], words_b: dict[int, list[str]]) -> dict:
    """Match the codes of two runs one to one by the Jaccard overlap of their top words."""
    codes_a, codes_b = list(words_a), list(words_b)
    if not codes_a or not codes_b:
        return {"mean_overlap": 0.0, "pairs": []}
    overlap = np.array([[len(set(words_a[a]) & set(words_b[b])) / max(1, len(set(words_a[a]) | set(words_b[b])))
                         for b in codes_b] for a in codes_a])
    rows, cols = linear_sum_assignment(-overlap)
    pairs = [{"code_a": codes_a[r], "code_b": codes_b[c], "overlap": float(overlap[r, c])} for r, c in zip(rows, cols)]
    return {"mean_overlap": float(np.mean([p["overlap"] for p in pairs])), "pairs": pairs}


def _table(rows: list[dict], label: str) -> tuple[list[str], list[int], np.ndarray]:
    labels = sorted({r[label] for r in rows})
    codes = sorted({r["code"] for r in rows})
    table = np.zeros((len(labels), len(codes)), dtype=int)
    for r in rows:
        table[labels.index(r[label]), codes.index(r["code"])] += 1
    return labels, codes, table


def analyze(checkpoint: str | Path, data: str | Path, out: str | Path, compare: str | Path | None = None) -> dict:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    agent = Agent.load(checkpoint)
    dataset = DemoDataset(data, demo_augmentation=False)
    rows = transition_codes(agent, dataset)
    codes = [r["code"] for r in rows]
    stats = codebook_stats(torch.as_tensor(codes))
    report = {"checkpoint": str(checkpoint), "data": str(data), "transitions": len(rows),
              "codebook_size": agent.codebook_size, "codes_in_use": int(stats["usage"]),
              "perplexity": float(stats["perplexity"]), "alignment": {}, "top_words": top_words(rows), "images": {}}
    for label in LABELS:
        labels = [r[label] for r in rows]
        report["alignment"][label] = {
            "nmi": nmi(codes, labels), "nmi_chance": chance(nmi, codes, labels),
            "purity": purity(codes, labels), "purity_chance": chance(purity, codes, labels),
            "classes": len(set(labels)),
        }
    for label in ("phase", "task"):
        names, used, table = _table(rows, label)
        path = out / f"code_x_{label}.png"
        path.write_bytes(heatmap_png(table, names, [str(c) for c in used], f"{label} x skill code", "skill code"))
        report["images"][label] = str(path)
    if compare is not None:
        other_model = Config.from_dict(load_checkpoint(compare)["config"]).model
        # the same encoder saves building a second, unless the other model reads another encoder
        same = (other_model.text_encoder, other_model.text_features) == (agent.config.model.text_encoder,
                                                                         agent.encoder.features)
        other_agent = Agent.load(compare, encoder=agent.encoder if same else None)
        other = transition_codes(other_agent, dataset)
        report["stability"] = {"compare": str(compare), **word_stability(report["top_words"], top_words(other))}
    return report


def to_markdown(report: dict) -> str:
    lines = [f"{report['codes_in_use']} of {report['codebook_size']} codes in use over {report['transitions']} "
             f"demo transitions, perplexity {report['perplexity']:.2f}", "",
             "| code vs | classes | NMI | NMI (shuffled) | purity | purity (shuffled) |", "|---|---|---|---|---|---|"]
    for label, row in report["alignment"].items():
        lines.append(f"| {label} | {row['classes']} | {row['nmi']:.3f} | {row['nmi_chance']:.3f} | "
                     f"{row['purity']:.3f} | {row['purity_chance']:.3f} |")
    if "stability" in report:
        lines += ["", f"code-to-word stability against {report['stability']['compare']}: mean top-{TOP_WORDS} "
                      f"word overlap of matched codes {report['stability']['mean_overlap']:.2f}"]
    return "\n".join(lines)
