"""The tables (SQLAlchemy 2.0 declarative). Datetimes are always aware UTC."""

from datetime import UTC, datetime

from sqlalchemy import (
    JSON,
    CheckConstraint,
    DateTime,
    ForeignKey,
    Index,
    LargeBinary,
    Text,
    TypeDecorator,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

SOURCES = ("live", "eval", "predict")
STATUSES = ("queued", "running", "finished", "failed")


def utcnow() -> datetime:
    return datetime.now(UTC)


class UTCDateTime(TypeDecorator):
    """Aware UTC in and out: SQLite drops the zone, so it is put back on read."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value, dialect):
        return value.astimezone(UTC) if value is not None else None

    def process_result_value(self, value, dialect):
        if value is None:
            return None
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


def _one_of(column: str, values: tuple[str, ...]) -> CheckConstraint:
    listed = ", ".join(f"'{v}'" for v in values)
    return CheckConstraint(f"{column} IN ({listed})", name=f"ck_episodes_{column}")


class Base(DeclarativeBase):
    pass


class Run(Base):
    __tablename__ = "runs"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(unique=True)
    checkpoint: Mapped[str] = mapped_column(Text)
    identity: Mapped[dict] = mapped_column(JSON)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class Server(Base):
    """A running `experact serve` (or any process that runs episodes): it beats while it lives, so
    a starting server fails only the episodes of servers that stopped beating, never a live one's."""

    __tablename__ = "servers"

    id: Mapped[int] = mapped_column(primary_key=True)
    host: Mapped[str] = mapped_column(Text)
    pid: Mapped[int]
    started_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    heartbeat_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    # The lease's generation: random per registration, so a server whose row was swept (and whose id a
    # later server may get again) can never write as the owner of an episode (store.Lease).
    token: Mapped[str | None] = mapped_column(Text)


class Episode(Base):
    __tablename__ = "episodes"
    __table_args__ = (
        Index("ix_episodes_source_task", "source", "task"),
        Index("ix_episodes_status", "status"),
        _one_of("source", SOURCES),
        _one_of("status", STATUSES),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    run_id: Mapped[int | None] = mapped_column(ForeignKey("runs.id", ondelete="SET NULL"))
    server_id: Mapped[int | None] = mapped_column(
        ForeignKey("servers.id", ondelete="SET NULL")
    )  # who runs it
    task: Mapped[str]
    variation: Mapped[int | None]
    seed: Mapped[int | None]
    instruction: Mapped[str] = mapped_column(Text)
    source: Mapped[str]
    status: Mapped[str] = mapped_column(default="queued")
    success: Mapped[bool | None]
    failure: Mapped[str | None] = mapped_column(Text)
    forced_code: Mapped[int | None]
    max_steps: Mapped[int | None]
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    started_at: Mapped[datetime | None] = mapped_column(UTCDateTime)
    finished_at: Mapped[datetime | None] = mapped_column(UTCDateTime)
    seconds: Mapped[float | None]
    # what the service said of the request when it queued the episode: how the task and variation
    # were matched (and what the score means) and its warnings (words the variation lacks, ...)
    notes: Mapped[dict | None] = mapped_column(JSON)


class Step(Base):
    __tablename__ = "steps"
    __table_args__ = (UniqueConstraint("episode_id", "t"), Index("ix_steps_skill_code", "skill_code"))

    id: Mapped[int] = mapped_column(primary_key=True)
    episode_id: Mapped[int] = mapped_column(ForeignKey("episodes.id", ondelete="CASCADE"))
    t: Mapped[int]
    skill_code: Mapped[int | None]
    forced: Mapped[bool] = mapped_column(default=False)
    action: Mapped[dict] = mapped_column(JSON)
    confidences: Mapped[dict] = mapped_column(JSON)
    trace: Mapped[dict] = mapped_column(JSON)
    phase: Mapped[str | None]
    scene: Mapped[bytes | None] = mapped_column(LargeBinary)
    nearest: Mapped[
        str | None
    ]  # the task part the action's target ended nearest to (the simulator's, after it)


class Frame(Base):
    __tablename__ = "frames"
    __table_args__ = (UniqueConstraint("episode_id", "t", "camera"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    episode_id: Mapped[int] = mapped_column(ForeignKey("episodes.id", ondelete="CASCADE"))
    t: Mapped[int]
    camera: Mapped[str]
    png: Mapped[bytes] = mapped_column(LargeBinary)


class Prediction(Base):
    __tablename__ = "predictions"
    __table_args__ = (Index("ix_predictions_skill_code", "skill_code"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    run_id: Mapped[int | None] = mapped_column(ForeignKey("runs.id", ondelete="SET NULL"))
    instruction: Mapped[str] = mapped_column(Text)
    skill_code: Mapped[int | None]
    action: Mapped[dict] = mapped_column(JSON)
    trace: Mapped[dict] = mapped_column(JSON)
    latency_ms: Mapped[float]
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    forced: Mapped[bool] = mapped_column(default=False)  # a forced code: the agent did not choose it
    task: Mapped[str | None]  # the task the caller named, if any


NO_RUN = 0  # the counters' run for uses logged without one (a key column cannot be NULL)


# Counts kept pre-aggregated (bumped with each step/prediction) so the skills page is a cheap read.
# Per source (live, eval, predict), so that /predict probes can be kept apart from episodes, and
# per run, so that a server with several agents shows each one's codes (codes are per model).
class SkillWord(Base):
    __tablename__ = "skill_words"

    code: Mapped[int] = mapped_column(primary_key=True, autoincrement=False)
    word: Mapped[str] = mapped_column(primary_key=True)
    source: Mapped[str] = mapped_column(primary_key=True)
    run_id: Mapped[int] = mapped_column(primary_key=True, autoincrement=False, default=NO_RUN)
    count: Mapped[int] = mapped_column(default=0)


class SkillTask(Base):
    __tablename__ = "skill_tasks"

    code: Mapped[int] = mapped_column(primary_key=True, autoincrement=False)
    task: Mapped[str] = mapped_column(primary_key=True)
    source: Mapped[str] = mapped_column(primary_key=True)
    run_id: Mapped[int] = mapped_column(primary_key=True, autoincrement=False, default=NO_RUN)
    count: Mapped[int] = mapped_column(default=0)


class SchemaVersion(Base):
    __tablename__ = "schema_version"

    version: Mapped[int] = mapped_column(primary_key=True, autoincrement=False)
