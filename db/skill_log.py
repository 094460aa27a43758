"""What the skill log says of each code: its words, tasks, usage and example instructions, counted
per source and per run (each model has its own codes). Read-only; the counts are written by the Store."""

from collections import Counter
from datetime import datetime

from sqlalchemy import desc, func, select
from sqlalchemy.orm import Session, sessionmaker

from .models import SOURCES, Episode, Prediction, SkillTask, SkillWord, Step


def check(value: str, allowed: tuple[str, ...], what: str) -> None:
    if value not in allowed:
        raise ValueError(f"{what} must be one of {', '.join(allowed)}, got {value!r}")


class SkillLogReads:
    """The Store's skill-log reads (a mixin: it reads through the Store's `_reader`)."""

    _reader: sessionmaker[Session]

    def skill_words(self, code: int | None = None, sources: tuple[str, ...] | None = None,
                    runs: tuple[int, ...] | None = None) -> dict[int, dict[str, int]]:
        """{code: {word: count}}, words most counted first; only codes with counts. `sources` (of
        SOURCES; None: all) picks which uses count: the episodes' (live, eval), /predict's; `runs`
        (None: all) whose: one agent's runs, since each model has its own codes."""
        return self._counts(SkillWord, SkillWord.word, code, sources, runs)

    def skill_tasks(self, sources: tuple[str, ...] | None = None,
                    runs: tuple[int, ...] | None = None) -> dict[int, dict[str, int]]:
        return self._counts(SkillTask, SkillTask.task, None, sources, runs)

    def _counts(self, model, key, code: int | None, sources: tuple[str, ...] | None,
                runs: tuple[int, ...] | None) -> dict[int, dict[str, int]]:
        total = func.sum(model.count).label("total")
        query = select(model.code, key, total).group_by(model.code, key).order_by(model.code, total.desc(), key)
        if code is not None:
            query = query.where(model.code == code)
        if sources is not None:
            for source in sources:
                check(source, SOURCES, "source")
            query = query.where(model.source.in_(sources))
        if runs is not None:
            query = query.where(model.run_id.in_(runs))
        out: dict[int, dict[str, int]] = {}
        with self._reader() as s:
            for c, k, n in s.execute(query):
                out.setdefault(c, {})[k] = int(n)
        return out

    def skill_usage(self, sources: tuple[str, ...] | None = None, runs: tuple[int, ...] | None = None) -> dict[int, dict]:
        """Per code, what the episodes' own uses of it were (forced ones left out; /predict calls have
        no episode): steps, episodes, the expert phases they matched, the step indices (a histogram),
        the share of its actions that close the gripper, their mean height (m) and the task parts
        they ended nearest to (the three most common, of the steps that recorded one)."""
        sources = tuple(src for src in (SOURCES if sources is None else sources) if src != "predict")
        if not sources:
            return {}
        query = (select(Step.skill_code, Step.t, Step.phase, Step.episode_id, Step.action, Step.nearest)
                 .join(Episode, Episode.id == Step.episode_id)
                 .where(Step.skill_code.is_not(None), Step.forced.is_(False), Episode.source.in_(sources)))
        if runs is not None:
            query = query.where(Episode.run_id.in_(runs))
        usage: dict[int, dict] = {}
        with self._reader() as s:
            for code, t, phase, episode_id, action, nearest in s.execute(query):
                row = usage.setdefault(code, {"steps": 0, "episodes": set(), "phases": Counter(), "step_index": Counter(),
                                              "closes": 0, "height": 0.0, "nearest": Counter()})
                if nearest:
                    row["nearest"][nearest] += 1
                row["steps"] += 1
                row["episodes"].add(episode_id)
                row["phases"][phase or "unlabelled"] += 1
                row["step_index"][t] += 1
                row["closes"] += not (action or {}).get("gripper_open", True)
                row["height"] += float(((action or {}).get("position") or (0, 0, 0))[2])
        return {code: {"steps": row["steps"], "episodes": len(row["episodes"]),
                       "phases": dict(row["phases"].most_common()),
                       "step_index": {int(t): n for t, n in sorted(row["step_index"].items())},
                       "closes_gripper": round(row["closes"] / row["steps"], 3),
                       "mean_height_m": round(row["height"] / row["steps"], 4),
                       # of the steps that recorded it (older logs did not)
                       "ends_nearest": dict(row["nearest"].most_common(3)),
                       "ends_nearest_known": sum(row["nearest"].values())} for code, row in usage.items()}

    def skill_examples(self, code: int, limit: int = 5, sources: tuple[str, ...] | None = None,
                       task: str | None = None, runs: tuple[int, ...] | None = None) -> list[str]:
        """Distinct instructions of episodes (via their steps) and predictions using `code` (their own
        choice, not a forced one), newest first; `sources` as for `skill_words`; `task`: of that task only."""
        sources = SOURCES if sources is None else sources
        used = select(Step.episode_id).where(Step.skill_code == code, Step.forced.is_(False))
        queries = []
        if set(sources) - {"predict"}:
            query = select(Episode.instruction, func.max(Episode.created_at).label("at")).where(
                Episode.id.in_(used), Episode.source.in_(sources))
            if runs is not None:
                query = query.where(Episode.run_id.in_(runs))
            queries.append((query.where(Episode.task == task) if task else query).group_by(Episode.instruction))
        if "predict" in sources:
            query = select(Prediction.instruction, func.max(Prediction.created_at).label("at")).where(
                Prediction.skill_code == code, Prediction.forced.is_(False))
            if runs is not None:
                query = query.where(Prediction.run_id.in_(runs))
            queries.append((query.where(Prediction.task == task) if task else query).group_by(Prediction.instruction))
        latest: dict[str, datetime] = {}
        with self._reader() as s:
            for query in queries:  # the newest `limit` of each side hold the newest `limit` overall
                for instruction, at in s.execute(query.order_by(desc("at")).limit(limit)):
                    latest[instruction] = max(at, latest.get(instruction, at))
        return sorted(latest, key=latest.__getitem__, reverse=True)[:limit]
