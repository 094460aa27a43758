"""What the skill log says of each code: its words, tasks, usage and example instructions, counted
per source and per run (each model has its own codes). Read-only; the counts are written by the Store."""

from collections import Counter
from datetime import datetime

from sqlalchemy import case, desc, distinct, func, select
from sqlalchemy.orm import Session, sessionmaker

from .models import SOURCES, Episode, Prediction, SkillTask, SkillWord, Step


def check(value: str, allowed: tuple[str, ...], what: str) -> None:
    if value not in allowed:
        raise ValueError(f"{what} must be one of {', '.join(allowed)}, got {value!r}")


def check_sources(sources: tuple[str, ...]) -> None:
    for source in sources:
        check(source, SOURCES, "source")


class SkillLogReads:
    """The Store's skill-log reads (a mixin: it reads through the Store's `_reader`)."""

    _reader: sessionmaker[Session]

    def skill_words(
        self,
        code: int | None = None,
        sources: tuple[str, ...] | None = None,
        runs: tuple[int, ...] | None = None,
    ) -> dict[int, dict[str, int]]:
        """{code: {word: count}}, words most counted first; only codes with counts. `sources` (of
        SOURCES; None: all) picks which uses count: the episodes' (live, eval), /predict's; `runs`
        (None: all) whose: one agent's runs, since each model has its own codes."""
        return self._counts(SkillWord, SkillWord.word, code, sources, runs)

    def skill_tasks(
        self, sources: tuple[str, ...] | None = None, runs: tuple[int, ...] | None = None
    ) -> dict[int, dict[str, int]]:
        return self._counts(SkillTask, SkillTask.task, None, sources, runs)

    def _counts(
        self, model, key, code: int | None, sources: tuple[str, ...] | None, runs: tuple[int, ...] | None
    ) -> dict[int, dict[str, int]]:
        total = func.sum(model.count).label("total")
        query = (
            select(model.code, key, total).group_by(model.code, key).order_by(model.code, total.desc(), key)
        )
        if code is not None:
            query = query.where(model.code == code)
        if sources is not None:
            check_sources(sources)
            query = query.where(model.source.in_(sources))
        if runs is not None:
            query = query.where(model.run_id.in_(runs))
        out: dict[int, dict[str, int]] = {}
        with self._reader() as s:
            for c, k, n in s.execute(query):
                out.setdefault(c, {})[k] = int(n)
        return out

    def skill_usage(
        self, sources: tuple[str, ...] | None = None, runs: tuple[int, ...] | None = None
    ) -> dict[int, dict]:
        """Per code, what the episodes' own uses of it were (forced ones left out; /predict calls have
        no episode): steps, episodes, the expert phases they matched, the step indices (a histogram),
        the share of its actions that close the gripper, their mean height (m) and the task parts
        they ended nearest to (the three most common, of the steps that recorded one)."""
        sources = tuple(src for src in (SOURCES if sources is None else sources) if src != "predict")
        if not sources:
            return {}
        check_sources(sources)
        # counted in the database, a few rows per code back, however long the log
        own = [Step.skill_code.is_not(None), Step.forced.is_(False), Episode.source.in_(sources)]
        if runs is not None:
            own.append(Episode.run_id.in_(runs))

        def grouped(*columns, by=(), where=()):  # per code (and per `by`)
            query = select(Step.skill_code, *by, *columns).join(Episode, Episode.id == Step.episode_id)
            with self._reader() as s:
                return s.execute(query.where(*own, *where).group_by(Step.skill_code, *by)).all()

        closes = func.sum(case((Step.action["gripper_open"].as_boolean().is_(False), 1), else_=0))
        height = func.sum(func.coalesce(Step.action[("position", 2)].as_float(), 0.0))
        usage = {
            code: {
                "steps": int(steps),
                "episodes": int(episodes),
                "phases": Counter(),
                "step_index": {},
                "closes_gripper": round(int(closed) / steps, 3),
                "mean_height_m": round(float(up) / steps, 4),
                "nearest": Counter(),
            }
            for code, steps, episodes, closed, up in grouped(
                func.count(), func.count(distinct(Step.episode_id)), closes, height
            )
        }
        for code, phase, n in grouped(func.count(), by=(Step.phase,)):
            usage[code]["phases"][phase or "unlabelled"] += n
        for code, t, n in grouped(func.count(), by=(Step.t,)):
            usage[code]["step_index"][int(t)] = int(n)
        for code, nearest, n in grouped(func.count(), by=(Step.nearest,), where=(Step.nearest.is_not(None),)):
            usage[code]["nearest"][nearest] += n
        for row in usage.values():
            row["phases"] = dict(row["phases"].most_common())
            row["step_index"] = dict(sorted(row["step_index"].items()))
            # of the steps that recorded it (older logs did not)
            nearest = row.pop("nearest")
            row["ends_nearest"], row["ends_nearest_known"] = (
                dict(nearest.most_common(3)),
                sum(nearest.values()),
            )
        return usage

    def skill_examples(
        self,
        code: int,
        limit: int = 5,
        sources: tuple[str, ...] | None = None,
        task: str | None = None,
        runs: tuple[int, ...] | None = None,
    ) -> list[str]:
        """Distinct instructions of episodes (via their steps) and predictions using `code` (their own
        choice, not a forced one), newest first; `sources` as for `skill_words`; `task`: of that task only."""
        sources = SOURCES if sources is None else sources
        used = select(Step.episode_id).where(Step.skill_code == code, Step.forced.is_(False))
        queries = []
        if set(sources) - {"predict"}:
            query = select(Episode.instruction, func.max(Episode.created_at).label("at")).where(
                Episode.id.in_(used), Episode.source.in_(sources)
            )
            if runs is not None:
                query = query.where(Episode.run_id.in_(runs))
            queries.append(
                (query.where(Episode.task == task) if task else query).group_by(Episode.instruction)
            )
        if "predict" in sources:
            query = select(Prediction.instruction, func.max(Prediction.created_at).label("at")).where(
                Prediction.skill_code == code, Prediction.forced.is_(False)
            )
            if runs is not None:
                query = query.where(Prediction.run_id.in_(runs))
            queries.append(
                (query.where(Prediction.task == task) if task else query).group_by(Prediction.instruction)
            )
        latest: dict[str, datetime] = {}
        with self._reader() as s:
            for query in queries:  # the newest `limit` of each side hold the newest `limit` overall
                for instruction, at in s.execute(query.order_by(desc("at")).limit(limit)):
                    latest[instruction] = max(at, latest.get(instruction, at))
        return sorted(latest, key=latest.__getitem__, reverse=True)[:limit]
