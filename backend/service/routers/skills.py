"""The skill log: what each code was used for, as counts, word clouds and heatmaps."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from fastapi import APIRouter, Depends, HTTPException, Query
from fastapi.responses import Response

from backend.evaluation import figures
from backend.service.resources import Services
from backend.service.routers.deps import AgentQuery, runs, served, services
from backend.service.schemas import SkillCode
from backend.service.word_odds import log_odds_z
from model.skill import check_codes
from sim.geometry import TABLE_HEIGHT

router = APIRouter(prefix="/skills", tags=["skills"])
TOP_WORDS = 12
MATRIX_WORDS = 40  # the most used words; the long tail would make the heatmap unreadable


def _check_code(s: Services, code: int, agent: str | None) -> None:
    try:
        check_codes(code, served(s, agent).agent.codebook_size)
    except ValueError as exc:
        raise HTTPException(status_code=404, detail=str(exc)) from None


def _above_table(usage: dict | None) -> dict | None:
    """The store's usage with the actions' mean height measured from the table top, as people read it."""
    if usage is None:
        return None
    return {**usage, "mean_height_above_table_m": round(usage["mean_height_m"] - TABLE_HEIGHT, 4)}


# Which uses of a code count: the episodes' (live and evaluation) unless /predict's are mixed in.
SOURCE_CHOICES = {
    "episodes": ("live", "eval"),
    "all": ("live", "eval", "predict"),
    "live": ("live",),
    "eval": ("eval",),
    "predict": ("predict",),
}
Source = Query(
    "episodes",
    pattern="^(episodes|all|live|eval|predict)$",
    description="whose uses count: episodes (live and evaluation, the default), all (with /predict's), "
    "live, eval or predict",
)


@router.get("")
def skills(source: str = Source, agent: AgentQuery = None, s: Services = Depends(services)) -> dict:
    """Each logged code's words, tasks, examples and usage; `agent`: that agent's uses only."""
    sources, of = SOURCE_CHOICES[source], runs(s, agent)
    words, tasks = (
        s.store.skill_words(sources=sources, runs=of),
        s.store.skill_tasks(sources=sources, runs=of),
    )
    usage = s.store.skill_usage(sources=sources, runs=of)
    specificity = log_odds_z(words)
    codes = []
    for code in sorted(set(words) | set(tasks)):
        counts = tasks.get(code, {})
        top = sorted(words.get(code, {}).items(), key=lambda kv: (-kv[1], kv[0]))[:TOP_WORDS]
        specific = sorted(
            ((w, round(z, 2)) for w, z in specificity.get(code, {}).items() if z > 0 and words[code].get(w)),
            key=lambda kv: (-kv[1], kv[0]),
        )[:TOP_WORDS]
        codes.append(
            {
                "code": code,
                "count": sum(counts.values()) or sum(words.get(code, {}).values()),
                "top_words": top,
                "specific_words": specific,
                "tasks": dict(sorted(counts.items(), key=lambda kv: -kv[1])),
                "examples": s.store.skill_examples(code, limit=5, sources=sources, runs=of),
                # examples drawn from its top tasks, so that they never contradict them
                "examples_by_task": {
                    task: s.store.skill_examples(code, limit=2, sources=sources, task=task, runs=of)
                    for task, _ in sorted(counts.items(), key=lambda kv: -kv[1])[:3]
                },
                "usage": _above_table(usage.get(code)),
            }
        )
    codes.sort(key=lambda row: -row["count"])
    model = served(s, agent)
    return {
        "agent": agent,
        "codebook_size": model.agent.codebook_size,
        "trained": model.agent.trained_steps > 0,
        "source": source,
        "codes": codes,
    }


@router.get("/words")
def words(
    rank: str = Query(
        "specificity",
        pattern="^(specificity|count)$",
        description="specificity: the word's log-odds z-score for the code against all others "
        "(Monroe et al. 2008); count: how often it came with the code",
    ),
    source: str = Source,
    limit: int = Query(TOP_WORDS, ge=1, le=200),
    agent: AgentQuery = None,
    s: Services = Depends(services),
) -> dict:
    """Per code, its top words, each with its `score` (the log-odds z; for rank=count too) and `count`."""
    counts = s.store.skill_words(sources=SOURCE_CHOICES[source], runs=runs(s, agent))
    z = log_odds_z(counts)
    codes = {}
    for code, words_of in counts.items():
        rows = [
            {"word": w, "score": round(z.get(code, {}).get(w, 0.0), 3), "count": n}
            for w, n in words_of.items()
        ]
        key = (
            (lambda r: (-r["score"], -r["count"], r["word"]))
            if rank == "specificity"
            else (lambda r: (-r["count"], -r["score"], r["word"]))
        )
        codes[str(code)] = sorted(rows, key=key)[:limit]
    return {"rank": rank, "source": source, "agent": agent, "codes": codes}


Weighting = Query(
    "specific",
    pattern="^(specific|count)$",
    description="specific: sized by the word's log-odds z-score for this code against all others "
    "(Monroe et al. 2008); count: by raw count",
)


def _frequencies(s: Services, code: int, weighting: str, source: str, agent: str | None) -> dict[str, float]:
    _check_code(s, code, agent)
    words = s.store.skill_words(sources=SOURCE_CHOICES[source], runs=runs(s, agent))
    frequencies = words.get(code, {})
    if not frequencies:
        raise HTTPException(status_code=404, detail=f"no words logged for skill code {code} yet")
    if weighting == "count":
        return frequencies
    specific = {w: z for w, z in log_odds_z(words)[code].items() if z > 0 and frequencies.get(w)}
    if not specific:  # one code in the log: nothing to contrast it with
        raise HTTPException(
            status_code=404,
            detail=f"no word is more specific to code {code} than to the others (try weighting=count)",
        )
    return specific


ANALYSIS_FOLDER = "analysis"  # beside a checkpoint: what `experact analyze --out` wrote for it
ANALYSIS_IMAGES = {"phase": "code_x_phase.png", "task": "code_x_task.png"}


def _analysis_folder(s: Services, agent: str | None) -> Path | None:
    model = served(s, agent).agent
    if not model.trained_steps:
        return None
    folder = Path(model.source).parent / ANALYSIS_FOLDER
    return folder if (folder / "analysis.json").is_file() else None


@router.get("/analysis")
def analysis(agent: AgentQuery = None, s: Services = Depends(services)) -> dict:
    """The agent's checkpoint's `experact analyze` report (NMI and purity of code vs task,
    variation and expert phase, beside shuffled-code baselines), when one ships beside it."""
    folder = _analysis_folder(s, agent)
    if folder is None:
        raise HTTPException(
            status_code=404,
            detail="no analysis ships with this agent: run experact analyze "
            "--checkpoint ... --out <checkpoint folder>/analysis",
        )
    report = json.loads((folder / "analysis.json").read_text())
    report.pop("images", None)  # file paths of the machine that wrote it; the API serves the images
    query = f"?agent={agent}" if agent else ""
    return {**report, "image_urls": {kind: f"/skills/analysis/{kind}.png{query}" for kind in ANALYSIS_IMAGES}}


@router.get("/analysis/{kind}.png", response_class=Response)
def analysis_image(kind: str, agent: AgentQuery = None, s: Services = Depends(services)) -> Response:
    folder = _analysis_folder(s, agent)
    if kind not in ANALYSIS_IMAGES or folder is None or not (folder / ANALYSIS_IMAGES[kind]).is_file():
        raise HTTPException(status_code=404, detail=f"no analysis image {kind!r}")
    return Response((folder / ANALYSIS_IMAGES[kind]).read_bytes(), media_type="image/png")


@router.get("/{code}/wordcloud.png", response_class=Response)
def wordcloud_png(
    code: SkillCode,
    weighting: str = Weighting,
    source: str = Source,
    agent: AgentQuery = None,
    s: Services = Depends(services),
) -> Response:
    return Response(
        figures.wordcloud_png(_frequencies(s, code, weighting, source, agent), code), media_type="image/png"
    )


@router.get("/{code}/wordcloud.svg", response_class=Response)
def wordcloud_svg(
    code: SkillCode,
    weighting: str = Weighting,
    source: str = Source,
    agent: AgentQuery = None,
    s: Services = Depends(services),
) -> Response:
    return Response(
        figures.wordcloud_svg(_frequencies(s, code, weighting, source, agent), code),
        media_type="image/svg+xml",
    )


def _matrix(
    counts: dict[int, dict[str, int]], limit: int | None = None
) -> tuple[list[int], list[str], list[list[int]]]:
    codes = sorted(counts)
    totals: dict[str, int] = {}
    for per_code in counts.values():
        for key, n in per_code.items():
            totals[key] = totals.get(key, 0) + n
    keys = sorted(totals, key=lambda k: (-totals[k], k))[:limit]
    return codes, keys, [[counts[c].get(k, 0) for c in codes] for k in keys]


def _ordered(
    counts: dict[int, dict[str, int]], limit: int | None = None
) -> tuple[list[int], list[str], list[list[int]]]:
    """The codes x keys table with alike rows and alike columns side by side (figures.cluster_order)."""
    codes, keys, table = _matrix(counts, limit)
    if not keys:
        return codes, keys, table
    rows, columns = figures.cluster_order(table)
    return (
        [codes[j] for j in columns],
        [keys[i] for i in rows],
        [[table[i][j] for j in columns] for i in rows],
    )


def _codebook(s: Services, source: str, agent: str | None) -> list[dict]:
    """Each code's vector projected to 2D, its uses and its two most specific words."""
    skill = getattr(served(s, agent).agent.net, "skill", None)
    if skill is None:
        raise HTTPException(status_code=404, detail="this model has no skill level (no codebook)")
    sources, of = SOURCE_CHOICES[source], runs(s, agent)
    points = figures.project_2d(skill.codebook.detach().cpu().numpy())
    tasks, words = (
        s.store.skill_tasks(sources=sources, runs=of),
        s.store.skill_words(sources=sources, runs=of),
    )
    z = log_odds_z(words)
    rows = []
    for code, (x, y) in enumerate(points):
        specific = sorted(
            ((w, v) for w, v in z.get(code, {}).items() if v > 0), key=lambda kv: (-kv[1], kv[0])
        )[:2]
        rows.append(
            {
                "code": code,
                "x": round(float(x), 4),
                "y": round(float(y), 4),
                "uses": sum(tasks.get(code, {}).values()) or sum(words.get(code, {}).values()),
                "words": [w for w, _ in specific],
            }
        )
    return rows


@router.get("/codebook")
def codebook(source: str = Source, agent: AgentQuery = None, s: Services = Depends(services)) -> dict:
    """The codebook's vectors projected to 2D (first two principal components), each code with its
    uses and its most specific words: codes that sit together have near vectors."""
    return {"source": source, "agent": agent, "codes": _codebook(s, source, agent)}


@router.get("/codebook.png", response_class=Response)
def codebook_png(source: str = Source, agent: AgentQuery = None, s: Services = Depends(services)) -> Response:
    rows = _codebook(s, source, agent)
    png = figures.codebook_png(
        np.array([[r["x"], r["y"]] for r in rows]),
        [r["uses"] for r in rows],
        [", ".join(r["words"]) for r in rows],
    )
    return Response(png, media_type="image/png")


@router.get("/matrix")
def matrix(source: str = Source, agent: AgentQuery = None, s: Services = Depends(services)) -> dict:
    """Words and tasks by code, rows and columns ordered by clustering (alike ones side by side)."""
    sources, of = SOURCE_CHOICES[source], runs(s, agent)
    words, tasks = (
        s.store.skill_words(sources=sources, runs=of),
        s.store.skill_tasks(sources=sources, runs=of),
    )
    word_codes, word_keys, word_counts = _ordered(words, MATRIX_WORDS)
    task_codes, task_keys, task_counts = _ordered(tasks)
    return {
        "source": source,
        "agent": agent,
        "words": {"codes": word_codes, "rows": word_keys, "counts": word_counts},
        "tasks": {"codes": task_codes, "rows": task_keys, "counts": task_counts},
    }


def _heatmap(counts: dict[int, dict[str, int]], what: str, limit: int | None) -> Response:
    codes, keys, table = _ordered(counts, limit)
    if not keys:
        raise HTTPException(status_code=404, detail="no skill codes logged yet")
    png = figures.heatmap_png(
        np.array(table), keys, [str(c) for c in codes], f"{what} x skill code", "skill code"
    )
    return Response(png, media_type="image/png")


@router.get("/matrix/words.png", response_class=Response)
def word_heatmap(source: str = Source, agent: AgentQuery = None, s: Services = Depends(services)) -> Response:
    return _heatmap(
        s.store.skill_words(sources=SOURCE_CHOICES[source], runs=runs(s, agent)), "word", MATRIX_WORDS
    )


@router.get("/matrix/tasks.png", response_class=Response)
def task_heatmap(source: str = Source, agent: AgentQuery = None, s: Services = Depends(services)) -> Response:
    return _heatmap(s.store.skill_tasks(sources=SOURCE_CHOICES[source], runs=runs(s, agent)), "task", None)
