"""What the log holds of each episode: summaries, steps, frames, scenes and counts, as plain dicts
(ISO UTC datetimes). Read-only; the Store writes them."""

from datetime import datetime

from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from .models import Episode, Frame, Prediction, Step

_STEP_COLUMNS = (
    Step.t,
    Step.skill_code,
    Step.forced,
    Step.action,
    Step.confidences,
    Step.trace,
    Step.phase,
    Step.nearest,
)


def _iso(dt: datetime | None) -> str | None:
    return dt.isoformat() if dt is not None else None


def _summary(ep: Episode, steps: int) -> dict:
    return {
        "id": ep.id,
        "task": ep.task,
        "variation": ep.variation,
        "seed": ep.seed,
        "instruction": ep.instruction,
        "source": ep.source,
        "status": ep.status,
        "success": ep.success,
        "failure": ep.failure,
        "forced_code": ep.forced_code,
        "steps": steps,
        "created_at": _iso(ep.created_at),
        "started_at": _iso(ep.started_at),
        "finished_at": _iso(ep.finished_at),
        "seconds": ep.seconds,
        "max_steps": ep.max_steps,
        "run_id": ep.run_id,
        "notes": ep.notes,
    }


class EpisodeReads:
    """The Store's episode reads (a mixin: it reads through the Store's `_reader`)."""

    _reader: sessionmaker[Session]

    def get_episode(self, episode_id: int, with_steps: bool = True) -> dict | None:
        with self._reader() as s:
            ep = s.get(Episode, episode_id)
            if ep is None:
                return None
            n = s.scalar(select(func.count()).select_from(Step).where(Step.episode_id == episode_id))
            out = _summary(ep, n)
            if with_steps:
                out["steps_detail"] = self._steps(s, episode_id, -1)
                out["frame_ts"] = list(
                    s.scalars(
                        select(Frame.t).where(Frame.episode_id == episode_id).distinct().order_by(Frame.t)
                    )
                )
            return out

    def list_episodes(
        self,
        task: str | None = None,
        source: str | None = None,
        status: str | None = None,
        success: bool | None = None,
        limit: int = 50,
        offset: int = 0,
        runs: tuple[int, ...] | None = None,
    ) -> tuple[int, list[dict]]:
        """(total matching, one page of summaries newest first); `runs`: of those runs only."""
        filters = [
            column == value
            for column, value in (
                (Episode.task, task),
                (Episode.source, source),
                (Episode.status, status),
                (Episode.success, success),
            )
            if value is not None
        ]
        if runs is not None:
            filters.append(Episode.run_id.in_(runs))
        steps = select(func.count(Step.id)).where(Step.episode_id == Episode.id).scalar_subquery()
        with self._reader() as s:
            total = s.scalar(select(func.count()).select_from(Episode).where(*filters))
            rows = s.execute(
                select(Episode, steps).where(*filters).order_by(Episode.id.desc()).limit(limit).offset(offset)
            ).all()
            return total, [_summary(ep, n) for ep, n in rows]

    def get_steps_after(self, episode_id: int, t: int) -> list[dict]:
        """Steps with step.t > t, in order (for streaming)."""
        with self._reader() as s:
            return self._steps(s, episode_id, t)

    @staticmethod
    def _steps(s: Session, episode_id: int, after: int) -> list[dict]:
        rows = s.execute(
            select(*_STEP_COLUMNS).where(Step.episode_id == episode_id, Step.t > after).order_by(Step.t)
        )
        return [row._asdict() for row in rows]

    def get_frame(self, episode_id: int, t: int, camera: str) -> bytes | None:
        with self._reader() as s:
            return s.scalar(
                select(Frame.png).where(Frame.episode_id == episode_id, Frame.t == t, Frame.camera == camera)
            )

    def get_scene(self, episode_id: int, t: int) -> bytes | None:
        with self._reader() as s:
            return s.scalar(select(Step.scene).where(Step.episode_id == episode_id, Step.t == t))

    def get_scenes(self, episode_id: int) -> list[tuple[int, bytes | None]]:
        with self._reader() as s:
            rows = s.execute(select(Step.t, Step.scene).where(Step.episode_id == episode_id).order_by(Step.t))
            return [(t, scene) for t, scene in rows]

    def count_predictions(self) -> int:
        with self._reader() as s:
            return s.scalar(select(func.count()).select_from(Prediction))

    def count_episodes(self, source: str | None = None, runs: tuple[int, ...] | None = None) -> int:
        query = select(func.count()).select_from(Episode)
        if source is not None:
            query = query.where(Episode.source == source)
        if runs is not None:
            query = query.where(Episode.run_id.in_(runs))
        with self._reader() as s:
            return s.scalar(query)

    def activity(self) -> dict[str, int]:
        """What the pages watch change: episodes by status and steps logged (three counts, no scans
        beyond the status index and the steps' row count)."""
        with self._reader() as s:
            by_status = dict(s.execute(select(Episode.status, func.count()).group_by(Episode.status)).all())
            steps = s.scalar(select(func.count()).select_from(Step))
        return {
            "episodes": sum(by_status.values()),
            "running": by_status.get("running", 0),
            "queued": by_status.get("queued", 0),
            "steps": steps,
        }
