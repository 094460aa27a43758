"""The model card a person reads (README.md beside a shipped agent), written from its card.json and
its code analysis, so that the page can never say what the measurements do not."""

from __future__ import annotations

from backend.evaluation.paper import PAPER_TABLE1, PAPER_TASKS
from backend.evaluation.summary import wilson_interval

RULES = {
    "ignored": "collisions ignored, the paper's rule",
    "predicted": "the agent's own collision flag",
}


def _episodes(evaluation: dict, task: str) -> int:
    low, high = (int(v) for v in evaluation["seeds"][task].split(".."))
    return high - low + 1


def _cell(evaluation: dict | None, task: str, interval: bool = True) -> str:
    if evaluation is None or task not in evaluation["per_task"]:
        return "-"
    rate, n = evaluation["per_task"][task], _episodes(evaluation, task)
    if not interval:
        return f"{rate:.0%}"
    low, high = wilson_interval(round(rate * n), n)
    return f"{rate:.0%} ({low:.0%}-{high:.0%})"


def _mean(evaluation: dict | None) -> str:
    if evaluation is None:
        return "-"
    wins = round(evaluation["mean"] * evaluation["episodes"])
    low, high = wilson_interval(wins, evaluation["episodes"])
    return f"**{evaluation['mean']:.1%}** ({wins}/{evaluation['episodes']}; {low:.0%}-{high:.0%})"


def model_card_page(card: dict, analysis: dict | None = None, title: str = "the shipped agent") -> str:
    recipe, report = card["recipe"], card["report"]
    selection, paraphrases = card.get("selection"), report.get("paraphrases")
    other_rule = next(
        (key for key in card if key.startswith("report_") and key.endswith("_collisions")), None
    )
    other = card.get(other_rule) if other_rule else None
    encoder = card["text_encoder"]
    seconds = recipe["wall_seconds"]
    tasks = list(report["per_task"])
    lines = [
        f"# Model card: {title}",
        "",
        f"Written by `experact recipe {recipe['name']}` from `card.json` and `analysis/analysis.json`; "
        "every figure below is theirs. `checkpoint.pt` "
        f"({card['size_bytes'] / 1e6:.1f} MB, inference-only, sha256 `{card['sha256'][:12]}...`) is the agent, "
        "`eval_episodes.jsonl` its report episodes on the templates (they seed an empty database), "
        "`analysis/` its codes on the training demos.",
        "",
        f"**What it is.** {recipe['description']}. Configuration `{card['config']}`, bottom level "
        f"`{card['bottom_level']}`; text encoder {encoder.get('name')} ({encoder.get('source')}, "
        f"fingerprint `{encoder.get('fingerprint')}`).",
        "",
        f"**Data and training.** {card['data']['demos']} demos over {len(card['data']['tasks'])} tasks "
        f"({card['data']['transitions']:,} training samples), seed {card['seed']}; "
        f"{card['training_steps']:,} steps in {card['train_seconds']:,} s"
        + "".join(
            f"; {key.replace('_', ' ')}: {value}"
            for key, value in card.items()
            if key.startswith(("final_training_loss", "codebook_usage"))
        )
        + ".",
        "",
        f"**Decoding**, chosen on the selection seeds among "
        f"{', '.join(d['readout'] for d in recipe['decoding_candidates'])}: "
        f"`{recipe['chosen_decoding']['readout']}`.",
        "",
        "**How well it does**: success with its 95% interval, at most 25 keyframe actions an episode, a "
        "phrasing drawn per episode. Selection seeds: where the decoding was chosen. Report seeds: never "
        f"used for a choice, evaluated once, under {RULES[report.get('collisions', 'predicted')]}"
        + (f" and again under {RULES[other.get('collisions', 'predicted')]}" if other else "")
        + ".",
        "",
        "| task | selection | report, templates | report, paraphrases | "
        + (f"report, {other['collisions']} collisions | " if other else "")
        + "paper (Ex-PerAct multi lang) |",
        "|---|---|---|---|" + ("---|" if other else "") + "---|",
    ]
    for task in tasks:
        paper = PAPER_TABLE1["multi_lang"][PAPER_TASKS.index(task)] if task in PAPER_TASKS else "-"
        row = [task, _cell(selection, task, interval=False), _cell(report, task), _cell(paraphrases, task)]
        if other:
            row.append(_cell(other, task))
        lines.append("| " + " | ".join([*row, str(paper)]) + " |")
    means = [
        "**mean**",
        _mean(selection),
        _mean(report),
        _mean(paraphrases),
        *([_mean(other)] if other else []),
    ]
    lines.append("| " + " | ".join([*means, str(PAPER_TABLE1["multi_lang"][-1])]) + " |")
    seen, unseen = report.get("seen_colours", {}), report.get("unseen_colours", {})
    if seen or unseen:
        split = [
            f"{task} {seen.get(task, {}).get('successes', 0)}/{seen.get(task, {}).get('episodes', 0)} seen "
            f"against {unseen.get(task, {}).get('successes', 0)}/{unseen.get(task, {}).get('episodes', 0)} unseen"
            for task in sorted({*seen, *unseen})
        ]
        lines += [
            "",
            "Colour tasks on the report seeds, by whether the named colour was a target in that task's own "
            f"demos: {'; '.join(split)}.",
        ]
    if analysis:

        def measured(key: str) -> str:  # the figure beside its value with the codes shuffled
            return f"{analysis[key]['value']:.3f} (shuffled: {analysis[key]['shuffled']:.3f})"

        lines += [
            "",
            f"**Codes** (`analysis/`, on the training demos): {analysis['codes_in_use']} of "
            f"{analysis['codebook_size']} in use; NMI of code against the expert's phase "
            f"{measured('nmi_code_phase')}, the step index {measured('nmi_code_step')}, the task "
            f"{measured('nmi_code_task')}; what the code says of the phase beyond the step index, "
            f"I(code; phase | step) = {measured('cmi_code_phase_given_step')} nats.",
        ]
    lines += [
        "",
        f"**Reproduce.** `experact recipe {recipe['name']}` (`make agent`), trained at commit "
        f"`{str(card.get('git_commit_at_training'))[:7]}`: every stage resumes after a kill. Wall time "
        "over every invocation: "
        + ", ".join(f"{stage} {value:,.0f} s" for stage, value in seconds.items() if stage != "total")
        + f"; total {seconds['total'] / 3600:.1f} h.",
        "",
    ]
    return "\n".join(lines)
