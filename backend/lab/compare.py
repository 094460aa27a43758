"""`experact compare`: evaluations side by side, per task, with their 95% intervals.

Reads the `results.json` of several `experact eval` (or `reproduce`) runs, checks that they
cover the same tasks, and gives one table and one grouped bar chart, optionally beside a row
of the paper's Table 1. Whether the runs were played on the same seeds is reported: on the
same seeds two agents met the same layouts, so a difference is a difference of agents, and where
their episodes' outcomes are known too (the episode logs, or the outcomes a summary records),
each is compared with the first episode by episode (wins, losses and a two-sided sign test),
which tells a real difference from noise far better than two overlapping intervals do.
"""

from __future__ import annotations

import json
from pathlib import Path

from backend.evaluation.paper import PAPER_TABLE1, PAPER_TASKS, ROW_NAMES


def load_results(path: str | Path) -> dict:
    """A summary written by `experact eval`: the file itself, or the folder holding results.json; or
    an episode log (`.jsonl`, such as a shipped agent's eval_episodes.jsonl), summarised here."""
    path = Path(path)
    if path.suffix == ".jsonl" and path.is_file():
        return _log_summary(path)
    file = path / "results.json" if path.is_dir() else path
    if not file.is_file():
        raise FileNotFoundError(
            f"no evaluation results at {path} (expected results.json from `experact eval`)"
        )
    try:
        summary = json.loads(file.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{file} is not JSON: {exc}") from None
    if not isinstance(summary, dict) or not isinstance(summary.get("tasks"), dict) or not summary["tasks"]:
        raise ValueError(f"{file} is not an `experact eval` result (it has no per-task table)")
    for task, row in summary["tasks"].items():
        if not {"success", "episodes", "ci95"} <= set(row):
            raise ValueError(f"{file}: task {task!r} lacks success, episodes or ci95")
    return summary


def _log_summary(path: Path) -> dict:
    from backend.evaluation.rollout import read_episode_log
    from backend.evaluation.summary import task_table

    results = read_episode_log(path)
    if not results:
        raise ValueError(f"{path} holds no episodes")
    # compare reads the per-task table alone (its means and counts are derived from it)
    return {"tasks": task_table(results), "collisions": "not recorded in an episode log"}


def load_episodes(path: str | Path) -> dict[tuple[str, int], bool] | None:
    """Each episode's outcome as (task, seed) -> success: from the episode log itself or the one
    beside a summary (`episodes.jsonl`, written by `experact eval`), else from the summary's own
    `outcomes` (a kept result without its log), else None."""
    from backend.evaluation.rollout import read_episode_log

    path = Path(path)
    file = path if path.suffix == ".jsonl" else (path if path.is_dir() else path.parent) / "episodes.jsonl"
    if not file.is_file():
        return _recorded_outcomes(load_results(path))
    outcomes = {}
    for number, episode in enumerate(read_episode_log(file), start=1):
        if not isinstance(episode.seed, int) or not isinstance(episode.success, bool):
            raise ValueError(
                f"{file}:{number}: seed must be a whole number and success true or false, "
                f"got {episode.seed!r} and {episode.success!r}"
            )
        outcomes[(episode.task, episode.seed)] = episode.success
    return outcomes


def _recorded_outcomes(summary: dict) -> dict[tuple[str, int], bool] | None:
    outcomes = {}
    for task, row in summary["tasks"].items():
        seeds, marks = row.get("seeds"), row.get("outcomes")
        if (
            not isinstance(seeds, list)
            or not isinstance(marks, str)
            or len(seeds) != len(marks)
            or set(marks) - {"0", "1"}
        ):
            return None  # older results record no outcomes
        outcomes.update({(task, int(seed)): mark == "1" for seed, mark in zip(seeds, marks)})
    return outcomes


def _sign_test(wins: int, losses: int) -> float:
    """Two-sided exact sign test over the episodes where the two agents differ (ties drop out)."""
    from scipy.stats import binomtest

    return 1.0 if wins + losses == 0 else float(binomtest(wins, wins + losses, 0.5).pvalue)


def _paired(baseline: dict, other: dict, keys_by_task: dict[str, list]) -> dict:
    per_task, wins, losses = {}, 0, 0
    for task, keys in keys_by_task.items():
        won = sum(other[k] and not baseline[k] for k in keys)
        lost = sum(baseline[k] and not other[k] for k in keys)
        per_task[task] = {"wins": won, "losses": lost, "sign_test_p": _sign_test(won, lost)}
        wins, losses = wins + won, losses + lost
    return {"wins": wins, "losses": losses, "sign_test_p": _sign_test(wins, losses), "tasks": per_task}


def compare(
    summaries: dict[str, dict], paper_row: str | None = None, episodes: dict[str, dict | None] | None = None
) -> dict:
    """`summaries`: label -> a loaded result. Every result must cover the same tasks.
    `episodes`: label -> its episode log (`load_episodes`), for the paired comparison."""
    if not summaries:
        raise ValueError("give at least one evaluation to compare")
    labels = list(summaries)
    tasks = list(summaries[labels[0]]["tasks"])
    for label in labels[1:]:
        other = list(summaries[label]["tasks"])
        if set(other) != set(tasks):
            raise ValueError(
                f"{label!r} covers tasks {sorted(other)}, {labels[0]!r} covers {sorted(tasks)}: "
                "compare evaluations of the same tasks"
            )
    paper = None
    if paper_row is not None:
        if paper_row not in PAPER_TABLE1:
            raise ValueError(f"the paper has no row {paper_row!r}; choose from {sorted(PAPER_TABLE1)}")
        values = dict(zip(PAPER_TASKS, PAPER_TABLE1[paper_row]))
        missing = [t for t in tasks if t not in values]
        if missing:
            raise ValueError(f"the paper's table has no task {missing[0]!r}")
        paper = {
            "row": paper_row,
            "name": ROW_NAMES[paper_row],
            "tasks": {t: values[t] / 100 for t in tasks},
            "mean": PAPER_TABLE1[paper_row][-1] / 100 if set(tasks) == set(PAPER_TASKS) else None,
        }

    def seeds(summary, task):
        return summary["tasks"][task].get("seeds")

    first = summaries[labels[0]]
    same_seeds = all(
        seeds(s, t) is not None and seeds(s, t) == seeds(first, t) for s in summaries.values() for t in tasks
    )
    rows = {}
    for label, summary in summaries.items():
        table = summary["tasks"]
        per_task = {
            t: {
                "success": table[t]["success"],
                "ci95": table[t]["ci95"],
                "episodes": table[t]["episodes"],
                "successes": round(table[t]["success"] * table[t]["episodes"]),
            }
            for t in tasks
        }
        rows[label] = {
            "agent": summary.get("agent"),
            "tasks": per_task,
            "collisions": summary.get("collisions", "predicted"),
            "mean": sum(row["success"] for row in per_task.values()) / len(tasks),
            "successes": sum(row["successes"] for row in per_task.values()),
            "episodes": sum(row["episodes"] for row in per_task.values()),
        }
    return {
        "tasks": tasks,
        "rows": rows,
        "same_seeds": same_seeds,
        "paper": paper,
        "paired": _paired_rows(summaries, episodes or {}, tasks) if same_seeds else None,
    }


def _paired_rows(
    summaries: dict[str, dict], episodes: dict[str, dict | None], tasks: list[str]
) -> dict | None:
    """Each evaluation against the first, episode by episode; None unless every one has its log."""
    labels = list(summaries)
    if len(labels) < 2 or any(episodes.get(label) is None for label in labels):
        return None
    first = summaries[labels[0]]["tasks"]
    keys_by_task = {t: [(t, int(seed)) for seed in first[t]["seeds"]] for t in tasks}
    for label in labels:  # a log that is not its summary's (a stale or cut copy) must not be paired
        log, table = episodes[label], summaries[label]["tasks"]
        for task, keys in keys_by_task.items():
            missing = [k for k in keys if k not in log]
            if missing:
                raise ValueError(
                    f"{label!r}: its episodes.jsonl lacks {len(missing)} of the {task} episodes its "
                    f"results.json counts (seed {missing[0][1]} first)"
                )
            if sum(log[k] for k in keys) != round(table[task]["success"] * table[task]["episodes"]):
                raise ValueError(
                    f"{label!r}: its episodes.jsonl and results.json disagree on {task}'s successes"
                )
    baseline = episodes[labels[0]]
    return {
        "baseline": labels[0],
        "rows": {label: _paired(baseline, episodes[label], keys_by_task) for label in labels[1:]},
    }


def to_markdown(comparison: dict) -> str:
    labels, tasks, paper = list(comparison["rows"]), comparison["tasks"], comparison["paper"]
    header = ["task", *labels] + ([f"paper: {paper['name']}"] if paper else [])
    lines = ["| " + " | ".join(header) + " |", "|---" * len(header) + "|"]
    for task in tasks:
        cells = [f"{comparison['rows'][label]['tasks'][task]['success']:.0%}" for label in labels]
        if paper:
            cells.append(f"{paper['tasks'][task]:.0%}")
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    means = [
        f"**{row['mean']:.1%}** ({row['successes']} of {row['episodes']})"
        for row in comparison["rows"].values()
    ]
    if paper:
        means.append(f"{paper['mean']:.1%}" if paper["mean"] is not None else "-")
    lines.append("| **mean** | " + " | ".join(means) + " |")
    lines.append("")
    lines.append(
        "The same seeds in every evaluation."
        if comparison["same_seeds"]
        else "Not the same seeds in every evaluation: the agents met different layouts."
    )
    rules = {label: row.get("collisions", "predicted") for label, row in comparison["rows"].items()}
    lines.append(
        "Collisions: "
        + ", ".join(f"{label} {rule}" for label, rule in rules.items())
        + (" (the paper's figures: ignored, as the authors' agent acts)" if paper else "")
        + "."
    )
    paired = comparison.get("paired")
    if paired:
        others = list(paired["rows"])
        lines += [
            "",
            f"Episode by episode against {paired['baseline']}: episodes won (+) and lost (-) where "
            "it lost or won them, two-sided sign test p.",
            "",
            "| task | " + " | ".join(others) + " |",
            "|---" * (len(others) + 1) + "|",
        ]
        for task in tasks:
            cells = [_wins_losses(paired["rows"][o]["tasks"][task]) for o in others]
            lines.append(f"| {task} | " + " | ".join(cells) + " |")
        lines.append(
            "| **all** | " + " | ".join(f"**{_wins_losses(paired['rows'][o])}**" for o in others) + " |"
        )
    return "\n".join(lines)


def _wins_losses(row: dict) -> str:
    return f"+{row['wins']} / -{row['losses']} (p = {row['sign_test_p']:.2g})"


def plot(comparison: dict, path: str | Path) -> Path:
    """Grouped bars per task, one colour per evaluation, whiskers for the 95% intervals."""
    import numpy as np

    from backend.evaluation.figures import plt, save_figure  # matplotlib, Agg backend (no display)

    tasks, rows, paper = comparison["tasks"], comparison["rows"], comparison["paper"]
    groups = len(rows) + (1 if paper else 0)
    width = 0.8 / groups
    x = np.arange(len(tasks))
    fig, ax = plt.subplots(figsize=(max(8.0, 1.3 * len(tasks) + 2), 4.2))
    for i, (label, row) in enumerate(rows.items()):
        rates = np.array([row["tasks"][t]["success"] for t in tasks]) * 100
        low = rates - np.array([row["tasks"][t]["ci95"][0] for t in tasks]) * 100
        high = np.array([row["tasks"][t]["ci95"][1] for t in tasks]) * 100 - rates
        ax.bar(
            x + (i - (groups - 1) / 2) * width,
            rates,
            width,
            yerr=[low, high],
            capsize=2,
            label=f"{label} (mean {row['mean']:.1%})",
        )
    if paper:
        values = [paper["tasks"][t] * 100 for t in tasks]
        mean = f" (mean {paper['mean']:.1%})" if paper["mean"] is not None else ""
        ax.bar(
            x + (groups - 1) / 2 * width,
            values,
            width,
            color="white",
            edgecolor="0.4",
            hatch="//",
            label=f"paper: {paper['name']}{mean}",
        )
    ax.set_xticks(x, tasks, rotation=30, ha="right")
    ax.set_ylim(0, 100)
    ax.set_ylabel("success (%), 95% interval")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(
        fontsize=8, loc="lower center", bbox_to_anchor=(0.5, 1.0), ncol=2, frameon=False
    )  # above the bars
    fig.tight_layout()
    return save_figure(fig, path)
