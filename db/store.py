"""The store: each write method is one transaction; reads return plain dicts (ISO UTC datetimes)."""

import secrets
from collections import Counter
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import timedelta

from sqlalchemy import delete, exc, or_, select, update
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.orm import Session, sessionmaker

from .episode_log import EpisodeReads
from .models import (
    NO_RUN,
    SOURCES,
    STATUSES,
    Episode,
    Frame,
    Prediction,
    Run,
    Server,
    SkillTask,
    SkillWord,
    Step,
    utcnow,
)
from .session import for_writes, init_db, make_engine, mask_url, url_kind
from .skill_log import SkillLogReads, check
from .words import instruction_words

_UPSERT = {"sqlite": sqlite.insert, "postgresql": postgresql.insert}


@dataclass(frozen=True)
class Lease:
    """A server's claim on the episodes it runs: its row in the servers table and the random token
    it registered with (a server id alone may be given again to a later server)."""

    server_id: int
    token: str


class LeaseLostError(RuntimeError):
    """The server no longer owns the episode: a peer failed it, or swept the server's row as gone."""


class Store(SkillLogReads, EpisodeReads):
    def __init__(self, url: str):
        self._url = mask_url(url)
        self._kind = url_kind(url)
        self.engine = make_engine(url)
        try:
            init_db(self.engine)
        except BaseException:
            self.engine.dispose()
            raise
        self._reader = sessionmaker(self.engine)
        self._writer = sessionmaker(for_writes(self.engine), expire_on_commit=False)

    @property
    def url(self) -> str:
        """The database URL, password masked."""
        return self._url

    @property
    def kind(self) -> str:
        return self._kind

    def close(self) -> None:
        self.engine.dispose()

    @contextmanager
    def _tx(self):
        """One write transaction: commits when the block ends, rolls everything back on any error."""
        try:
            with self._writer.begin() as s:
                yield s
        except exc.IntegrityError as e:
            raise ValueError(f"rejected by the database: {e.orig}") from e

    @staticmethod
    def _episode(s: Session, episode_id: int) -> Episode:
        ep = s.get(Episode, episode_id)
        if ep is None:
            raise KeyError(f"no episode {episode_id}")
        return ep

    # --- writes -------------------------------------------------------------------------------

    def ensure_run(self, name: str, checkpoint: str, identity: dict) -> int:
        """The id of the run called `name`, created if new (its checkpoint and identity updated)."""
        with self._tx() as s:
            run = s.scalar(select(Run).where(Run.name == name))
            if run is None:
                run = Run(name=name)
                s.add(run)
            run.checkpoint, run.identity = checkpoint, identity
            s.flush()
            return run.id

    def runs_of_checkpoint(self, sha256: str) -> tuple[int, ...]:
        """The runs whose identity names this checkpoint file (by its sha256): what one agent logged,
        served or evaluated, under whatever path."""
        with self._reader() as s:
            return tuple(
                run_id
                for run_id, identity in s.execute(select(Run.id, Run.identity).order_by(Run.id))
                if isinstance(identity, dict) and identity.get("sha256") == sha256
            )

    def create_episode(
        self,
        task: str,
        instruction: str,
        source: str,
        variation: int | None = None,
        seed: int | None = None,
        run_id: int | None = None,
        forced_code: int | None = None,
        max_steps: int | None = None,
        status: str = "queued",
        server_id: int | None = None,
        notes: dict | None = None,
        lease: "Lease | None" = None,
    ) -> int:
        """A new episode; with `lease`, queued as that server's only while its lease holds."""
        check(source, SOURCES, "source")
        check(status, STATUSES, "status")
        with self._tx() as s:
            if lease is not None:
                server_id = lease.server_id
                if (
                    s.scalar(
                        select(Server.id)
                        .where(Server.id == lease.server_id, Server.token == lease.token)
                        .with_for_update()
                    )
                    is None
                ):
                    raise LeaseLostError(
                        f"server {lease.server_id}'s lease is gone: it cannot queue episodes"
                    )
            ep = Episode(
                task=task,
                instruction=instruction,
                source=source,
                variation=variation,
                seed=seed,
                run_id=run_id,
                forced_code=forced_code,
                max_steps=max_steps,
                status=status,
                server_id=server_id,
                notes=notes,
            )
            if status == "running":
                ep.started_at = utcnow()
            s.add(ep)
            s.flush()
            return ep.id

    @staticmethod
    def _hold(s: Session, episode_id: int, lease: "Lease | None") -> None:
        """Within a write's transaction: the episode is still unfinished and owned by `lease`'s server,
        whose row still carries its token (one statement, which also locks the episode's row for the
        rest of the transaction); else LeaseLostError. No lease: an unfenced write (tests, tools)."""
        if lease is None:
            return
        holder = select(Server.id).where(Server.id == lease.server_id, Server.token == lease.token).exists()
        owned = s.execute(
            update(Episode)
            .where(
                Episode.id == episode_id,
                Episode.server_id == lease.server_id,
                Episode.status.in_(("queued", "running")),
                holder,
            )
            .values(status=Episode.status)
        ).rowcount
        if not owned:
            raise LeaseLostError(
                f"episode {episode_id} is no longer this server's (a peer failed it, or this "
                f"server's lease {lease.server_id} was swept as gone)"
            )

    def start_episode(self, episode_id: int, lease: "Lease | None" = None) -> None:
        with self._tx() as s:
            self._hold(s, episode_id, lease)
            ep = self._episode(s, episode_id)
            ep.status, ep.started_at = "running", utcnow()

    def add_step(
        self,
        episode_id: int,
        t: int,
        skill_code: int | None,
        forced: bool,
        action: dict,
        confidences: dict,
        trace: dict,
        frames: dict[str, bytes] | None = None,
        phase: str | None = None,
        scene: bytes | None = None,
        nearest: str | None = None,
        lease: "Lease | None" = None,
    ) -> None:
        """The step, the frames seen before it (same t) and its code's word/task counts, together
        (with `lease`, only while the episode is still that server's)."""
        with self._tx() as s:
            self._hold(s, episode_id, lease)
            ep = self._episode(s, episode_id)
            s.add(
                Step(
                    episode_id=episode_id,
                    t=t,
                    skill_code=skill_code,
                    forced=bool(forced),
                    action=action,
                    confidences=confidences,
                    trace=trace,
                    phase=phase,
                    scene=scene,
                    nearest=nearest,
                )
            )
            self._put_frames(s, episode_id, t, frames or {})
            # A forced code was not chosen by the agent from these words: it does not count.
            if skill_code is not None and not forced:
                self._count(s, skill_code, ep.instruction, ep.task, ep.source, ep.run_id)

    def add_frames(
        self, episode_id: int, t: int, frames: dict[str, bytes], lease: "Lease | None" = None
    ) -> None:
        """Frames without a step: the final observation, after the last action."""
        with self._tx() as s:
            self._hold(s, episode_id, lease)
            self._episode(s, episode_id)
            self._put_frames(s, episode_id, t, frames)

    def finish_episode(
        self,
        episode_id: int,
        success: bool | None,
        failure: str | None,
        status: str = "finished",
        lease: "Lease | None" = None,
    ) -> None:
        """The verdict; with `lease`, only while the episode is still that server's (a peer's verdict stands)."""
        check(status, ("finished", "failed"), "final status")
        with self._tx() as s:
            self._hold(s, episode_id, lease)
            ep = self._episode(s, episode_id)
            now = utcnow()
            ep.status, ep.success, ep.failure, ep.finished_at = status, success, failure, now
            ep.seconds = (now - ep.started_at).total_seconds() if ep.started_at else None

    def add_prediction(
        self,
        instruction: str,
        skill_code: int | None,
        action: dict,
        trace: dict,
        latency_ms: float,
        run_id: int | None = None,
        task: str | None = None,
        forced: bool = False,
    ) -> int:
        """A /predict answer; its code counts for its words (source "predict") unless it was forced."""
        with self._tx() as s:
            p = Prediction(
                instruction=instruction,
                skill_code=skill_code,
                action=action,
                trace=trace,
                latency_ms=latency_ms,
                run_id=run_id,
                forced=bool(forced),
                task=task,
            )
            s.add(p)
            s.flush()
            if skill_code is not None and not forced:
                self._count(s, skill_code, instruction, task, "predict", run_id)
            return p.id

    def record_episode(
        self,
        task: str,
        instruction: str,
        source: str,
        steps: list[dict],
        success: bool,
        failure: str | None,
        seconds: float,
        variation: int | None = None,
        seed: int | None = None,
        run_id: int | None = None,
        max_steps: int | None = None,
    ) -> int:
        """A finished episode and all its steps ({t, skill_code, action, confidences?, trace?,
        phase?}) in one transaction: evaluation logs whole episodes, never half of one."""
        check(source, SOURCES, "source")
        with self._tx() as s:
            now = utcnow()
            ep = Episode(
                task=task,
                instruction=instruction,
                source=source,
                variation=variation,
                seed=seed,
                run_id=run_id,
                max_steps=max_steps,
                status="finished",
                success=success,
                failure=failure,
                created_at=now,
                started_at=now - timedelta(seconds=seconds),
                finished_at=now,
                seconds=seconds,
            )
            s.add(ep)
            s.flush()
            for step in steps:
                s.add(
                    Step(
                        episode_id=ep.id,
                        t=int(step["t"]),
                        skill_code=step.get("skill_code"),
                        forced=bool(step.get("forced", False)),
                        action=step["action"],
                        confidences=step.get("confidences", {}),
                        trace=step.get("trace", {}),
                        phase=step.get("phase"),
                        nearest=step.get("nearest"),
                    )
                )
                if step.get("skill_code") is not None and not step.get("forced", False):
                    self._count(s, step["skill_code"], instruction, task, source, run_id)
            return ep.id

    # --- servers: who runs which episode ------------------------------------------------------

    def register_server(self, host: str, pid: int) -> Lease:
        """A new server's lease; it must `beat` at least every `stale_after_s` of `mark_interrupted`."""
        with self._tx() as s:
            server = Server(host=host, pid=pid, token=secrets.token_hex(16))
            s.add(server)
            s.flush()
            return Lease(server.id, server.token)

    def beat(self, lease: Lease) -> bool:
        """This server still lives: True while it holds its lease, False once a peer swept it as gone
        (it must then take no more work: its episodes are no longer its own)."""
        with self._tx() as s:
            return bool(
                s.execute(
                    update(Server)
                    .where(Server.id == lease.server_id, Server.token == lease.token)
                    .values(heartbeat_at=utcnow())
                ).rowcount
            )

    def retire_server(self, lease: Lease, failure: str = "server_stopped") -> int:
        """A server that stops: its unfinished episodes fail now (not at someone's next start), and it
        leaves the table. Returns how many episodes it failed (none once its lease is gone)."""
        with self._tx() as s:
            if (
                s.scalar(select(Server.id).where(Server.id == lease.server_id, Server.token == lease.token))
                is None
            ):
                return 0
            failed = self._fail_unfinished(s, Episode.server_id == lease.server_id, failure)
            s.execute(delete(Server).where(Server.id == lease.server_id))
            return failed

    def mark_interrupted(self, lease: Lease | None = None, stale_after_s: float = 30.0) -> int:
        """Fail the unfinished episodes of servers that are gone: no server, or one whose last beat is
        older than `stale_after_s` (a live server's, and `lease`'s own, are left alone), each timed to
        its server's last beat; the gone servers leave the table. Every running server calls this on
        its beat, so a killed one's episodes end within the limit and a beat. Returns how many."""
        with self._tx() as s:
            cutoff = utcnow() - timedelta(seconds=stale_after_s)
            own = lease.server_id if lease is not None else 0
            live = select(Server.id).where(or_(Server.heartbeat_at >= cutoff, Server.id == own))
            last_beats = dict(
                s.execute(select(Server.id, Server.heartbeat_at).where(Server.id.not_in(live))).all()
            )
            failed = self._fail_unfinished(
                s,
                or_(Episode.server_id.is_(None), Episode.server_id.not_in(live)),
                "server_restart",
                last_beats,
            )
            s.execute(delete(Server).where(Server.id.not_in(live)))
            return failed

    @staticmethod
    def _fail_unfinished(s: Session, which, failure: str, last_beats: dict | None = None) -> int:
        """Fail the unfinished episodes `which` selects, ended now, or at their server's last beat
        where `last_beats` ({server id: time}) knows it (the episode ran no longer than its server)."""
        now = utcnow()
        # locked as they are read (PostgreSQL; SQLite's writer already holds the database): an owner's
        # verdict committed meanwhile is seen, not overwritten
        eps = s.scalars(
            select(Episode).where(Episode.status.in_(("queued", "running")), which).with_for_update()
        ).all()
        for ep in eps:
            ended = (last_beats or {}).get(ep.server_id, now)
            if ep.started_at is not None:
                ended = max(ended, ep.started_at)
            ep.status, ep.failure, ep.finished_at = "failed", failure, ended
            ep.seconds = (ended - ep.started_at).total_seconds() if ep.started_at else None
        return len(eps)

    @staticmethod
    def _put_frames(s: Session, episode_id: int, t: int, frames: dict[str, bytes]) -> None:
        for camera, png in frames.items():
            if not isinstance(png, (bytes, bytearray, memoryview)):
                raise TypeError(f"frame {camera!r} at t={t} must be PNG bytes, got {type(png).__name__}")
            s.add(Frame(episode_id=episode_id, t=t, camera=camera, png=bytes(png)))
        s.flush()  # constraint errors surface here, inside the transaction

    def _count(
        self, s: Session, code: int, instruction: str, task: str | None, source: str, run_id: int | None
    ) -> None:
        run = NO_RUN if run_id is None else run_id
        self._bump(s, SkillWord, "word", code, Counter(instruction_words(instruction)), source, run)
        if task:
            self._bump(s, SkillTask, "task", code, Counter({task: 1}), source, run)

    def _bump(
        self, s: Session, model, key: str, code: int, counts: Counter, source: str, run_id: int
    ) -> None:
        """Add `counts` to (code, key, source, run) rows; an upsert, so concurrent writers never collide."""
        if not counts:
            return
        s.flush()
        rows = [
            {"code": code, key: k, "source": source, "run_id": run_id, "count": n} for k, n in counts.items()
        ]
        if self.kind in _UPSERT:
            ins = _UPSERT[self.kind](model.__table__)
            s.execute(
                ins.on_conflict_do_update(
                    index_elements=["code", key, "source", "run_id"],
                    set_={"count": model.__table__.c.count + ins.excluded["count"]},
                ),
                rows,
            )
            return
        for row in rows:  # other databases: read-modify-write inside this transaction
            existing = s.get(model, {"code": code, key: row[key], "source": source, "run_id": run_id})
            if existing is None:
                s.add(model(**row))
            else:
                existing.count += row["count"]
