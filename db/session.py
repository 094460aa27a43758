"""Engines (SQLite tuned for a multi-threaded server) and the versioned schema migration."""

import json
import re
from collections import Counter
from collections.abc import Callable

from sqlalchemy import (
    Connection,
    Engine,
    create_engine,
    delete,
    event,
    exc,
    inspect,
    select,
)
from sqlalchemy.engine import URL, make_url

from .models import NO_RUN, Base, SchemaVersion, Server, SkillTask, SkillWord
from .words import instruction_words


class DatabaseError(RuntimeError):
    """The database cannot be opened or used: malformed URL, unreachable server, not a database..."""


def mask_url(url: str | URL) -> str:
    """The URL with any password replaced by ***, safe to show in logs and errors."""
    try:
        return make_url(url).render_as_string(hide_password=True)
    except (exc.ArgumentError, ValueError, TypeError):  # unparsable: mask what looks like user:password@
        return re.sub(r"(://[^:/@]*:)[^@]*@", r"\1***@", str(url))


def _parse(url: str) -> URL:
    try:
        return make_url(url)
    except (exc.ArgumentError, ValueError, TypeError) as e:
        raise DatabaseError(
            f"malformed database URL {mask_url(url)!r}: expected e.g. 'sqlite:///path/to/file.db'"
            " or 'postgresql://user@host/name'"
        ) from e


def url_kind(url: str) -> str:
    """The backend name of a database URL: 'sqlite', 'postgresql', ..."""
    return _parse(url).get_backend_name()


def _json_default(obj):
    # numpy arrays and scalars (confidences, positions) serialize as plain lists/numbers.
    if hasattr(obj, "tolist"):
        return obj.tolist()
    raise TypeError(f"Object of type {type(obj).__name__} is not JSON serializable")


def _dumps(obj) -> str:
    return json.dumps(obj, default=_json_default)


def make_engine(url: str) -> Engine:
    """An engine for `url`; SQLite gets WAL, foreign keys, a busy timeout and real transactions."""
    parsed = _parse(url)
    kind = parsed.get_backend_name()
    kwargs: dict = {}
    if kind in ("sqlite", "postgresql", "mysql", "mariadb"):  # the dialects that take a JSON serializer
        kwargs["json_serializer"] = _dumps
    if kind == "sqlite":
        kwargs["connect_args"] = {"check_same_thread": False}  # server threads share the pool
    try:
        engine = create_engine(parsed, **kwargs)
    except (exc.ArgumentError, exc.NoSuchModuleError, ImportError, TypeError) as e:
        raise DatabaseError(f"cannot use database URL {mask_url(parsed)!r}: {e}") from e
    if kind == "sqlite":
        _configure_sqlite(engine)
    return engine


def _configure_sqlite(engine: Engine) -> None:
    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_conn, _record):
        # pysqlite would not BEGIN before DDL (so migrations would not be atomic): SQLAlchemy does it below.
        dbapi_conn.isolation_level = None
        cursor = dbapi_conn.cursor()
        try:
            for pragma in ("busy_timeout=5000", "foreign_keys=ON", "journal_mode=WAL", "synchronous=NORMAL"):
                cursor.execute(f"PRAGMA {pragma}")  # NORMAL is durable enough in WAL mode, and much faster
        finally:
            cursor.close()

    @event.listens_for(engine, "begin")
    def _on_begin(conn: Connection):
        # Writers BEGIN IMMEDIATE (see for_writes): they queue on busy_timeout for the write lock,
        # instead of failing when a deferred read transaction tries to upgrade after another commit.
        conn.exec_driver_sql("BEGIN " + conn.get_execution_options().get("sqlite_begin", "DEFERRED"))


def for_writes(engine: Engine) -> Engine:
    """The same engine (same pool) whose transactions take SQLite's write lock up front."""
    return engine.execution_options(sqlite_begin="IMMEDIATE")


# --- schema versions ---------------------------------------------------------------------------
# MIGRATIONS[v] brings a database from version v to v + 1; the current version is len(MIGRATIONS).
# A fresh database gets the current tables directly (create_all) and is stamped current.


def _v0_to_v1(conn: Connection) -> None:
    # Version 0: tables from before versioning, some maybe missing. Version 1 is the baseline schema.
    # When version 2 changes a table, freeze version 1's DDL here instead of using the current metadata.
    Base.metadata.create_all(conn)


def _v1_to_v2(conn: Connection) -> None:
    # Servers own the episodes they run (issue: a second server failed the first one's episodes).
    # Guarded: a version-0 database went through create_all above, which made both already.
    tables = set(inspect(conn).get_table_names())
    if "servers" not in tables:
        Server.__table__.create(conn)
    if "server_id" not in {column["name"] for column in inspect(conn).get_columns("episodes")}:
        conn.exec_driver_sql(
            "ALTER TABLE episodes ADD COLUMN server_id INTEGER REFERENCES servers(id) ON DELETE SET NULL"
        )


def _v2_to_v3(conn: Connection) -> None:
    # Word and task counts per source, /predict's forced flag and task (issue: forced codes and
    # /predict probes kept apart from what episodes chose). The counts are rebuilt from the steps
    # and predictions they were made from; /predict's task counts (no task was kept with a
    # prediction) are what the old totals hold beyond the steps'.
    columns = {column["name"] for column in inspect(conn).get_columns("predictions")}
    if "forced" not in columns:
        conn.exec_driver_sql("ALTER TABLE predictions ADD COLUMN forced BOOLEAN NOT NULL DEFAULT FALSE")
    if "task" not in columns:
        conn.exec_driver_sql("ALTER TABLE predictions ADD COLUMN task VARCHAR")
    if "source" in {column["name"] for column in inspect(conn).get_columns("skill_words")}:
        return  # made by a version-0 database's create_all, already per source
    old_tasks = Counter(
        {
            (code, task): n
            for code, task, n in conn.exec_driver_sql("SELECT code, task, count FROM skill_tasks")
        }
    )
    words, tasks = Counter(), Counter()
    steps = conn.exec_driver_sql(
        "SELECT s.skill_code, e.instruction, e.task, e.source FROM steps s JOIN episodes e ON e.id = s.episode_id "
        "WHERE s.skill_code IS NOT NULL AND NOT s.forced"
    )
    for code, instruction, task, source in steps:
        words.update({(code, word, source): n for word, n in Counter(instruction_words(instruction)).items()})
        tasks[(code, task, source)] += 1
    for code, instruction in conn.exec_driver_sql(
        "SELECT skill_code, instruction FROM predictions WHERE skill_code IS NOT NULL"
    ):
        words.update(
            {(code, word, "predict"): n for word, n in Counter(instruction_words(instruction)).items()}
        )
    from_steps = Counter()
    for (code, task, _), n in tasks.items():
        from_steps[(code, task)] += n
    for (code, task), n in old_tasks.items():
        if n > from_steps[(code, task)]:
            tasks[(code, task, "predict")] = n - from_steps[(code, task)]
    _replace_counts(conn, words, tasks)


def _v3_to_v4(conn: Connection) -> None:
    # Word and task counts per run as well (several agents on one server, each its own codes), and
    # the part each step's action ended nearest to (steps.nearest; unknown for older steps). The
    # counts are rebuilt from the steps and predictions they were made from, each under its
    # episode's or prediction's run; whatever the old totals hold beyond that (counts from before
    # version 3 kept no task with a prediction) stays under NO_RUN, so no total shrinks.
    if "nearest" not in {column["name"] for column in inspect(conn).get_columns("steps")}:
        conn.exec_driver_sql("ALTER TABLE steps ADD COLUMN nearest VARCHAR")
    # Always rebuilt (idempotent): version 3's step above creates these tables from the current
    # models, so a run_id column alone does not say the counts are per run.
    old_words = Counter(
        {
            (c, w, src): int(n)
            for c, w, src, n in conn.exec_driver_sql(
                "SELECT code, word, source, SUM(count) FROM skill_words GROUP BY code, word, source"
            )
        }
    )
    old_tasks = Counter(
        {
            (c, t, src): int(n)
            for c, t, src, n in conn.exec_driver_sql(
                "SELECT code, task, source, SUM(count) FROM skill_tasks GROUP BY code, task, source"
            )
        }
    )
    words, tasks = Counter(), Counter()
    uses = list(
        conn.exec_driver_sql(
            "SELECT s.skill_code, e.instruction, e.task, e.source, e.run_id FROM steps s "
            "JOIN episodes e ON e.id = s.episode_id WHERE s.skill_code IS NOT NULL AND NOT s.forced"
        )
    )
    uses += [
        (code, instruction, task, "predict", run_id)
        for code, instruction, task, run_id in conn.exec_driver_sql(
            "SELECT skill_code, instruction, task, run_id FROM predictions WHERE skill_code IS NOT NULL AND NOT forced"
        )
    ]
    for code, instruction, task, source, run_id in uses:
        run = NO_RUN if run_id is None else run_id
        words.update(
            {(code, word, source, run): n for word, n in Counter(instruction_words(instruction)).items()}
        )
        if task:
            tasks[(code, task, source, run)] += 1
    for counts, old in ((words, old_words), (tasks, old_tasks)):
        rebuilt = Counter()
        for (code, key, source, _), n in counts.items():
            rebuilt[(code, key, source)] += n
        for (code, key, source), n in old.items():
            if n > rebuilt[(code, key, source)]:
                counts[(code, key, source, NO_RUN)] += n - rebuilt[(code, key, source)]
    _replace_counts(conn, words, tasks)


def _replace_counts(conn: Connection, words: Counter, tasks: Counter) -> None:
    """Make skill_words and skill_tasks again from the current models, holding `words` and `tasks`
    ({(code, word or task, source[, run_id]): count}; without a run, the column's default)."""
    for table, key, counts in ((SkillWord.__table__, "word", words), (SkillTask.__table__, "task", tasks)):
        conn.exec_driver_sql(f"DROP TABLE {table.name}")
        table.create(conn)
        if counts:
            conn.execute(
                table.insert(),
                [dict(zip(("code", key, "source", "run_id"), k), count=n) for k, n in counts.items()],
            )


def _v4_to_v5(conn: Connection) -> None:
    # Each server's lease generation (servers.token): an episode's writes are made only while the
    # server that runs it still holds its lease (issue: a paused server undid its peer's verdict).
    # Servers of an older version have none: their leases are already void.
    if "token" not in {column["name"] for column in inspect(conn).get_columns("servers")}:
        conn.exec_driver_sql("ALTER TABLE servers ADD COLUMN token VARCHAR")


def _v5_to_v6(conn: Connection) -> None:
    # What the service said when it queued an episode (episodes.notes: the match, its warnings), so a
    # reopened episode says what was asked; older episodes have none.
    if "notes" not in {column["name"] for column in inspect(conn).get_columns("episodes")}:
        conn.exec_driver_sql("ALTER TABLE episodes ADD COLUMN notes JSON")


MIGRATIONS: list[Callable[[Connection], None]] = [
    _v0_to_v1,
    _v1_to_v2,
    _v2_to_v3,
    _v3_to_v4,
    _v4_to_v5,
    _v5_to_v6,
]


def _stamp(conn: Connection, version: int) -> None:
    conn.execute(delete(SchemaVersion))
    conn.execute(SchemaVersion.__table__.insert().values(version=version))


def _current_version(conn: Connection) -> int:
    """The database's version, creating the tables (and stamping) when it has none of ours."""
    tables = set(inspect(conn).get_table_names())
    if SchemaVersion.__tablename__ in tables:
        return conn.scalar(select(SchemaVersion.version)) or 0
    if tables & set(Base.metadata.tables):
        SchemaVersion.__table__.create(conn)
        _stamp(conn, 0)
        return 0
    Base.metadata.create_all(conn)
    _stamp(conn, len(MIGRATIONS))
    return len(MIGRATIONS)


def _migrate(engine: Engine) -> None:
    with engine.begin() as conn:
        version = _current_version(conn)
    if version > len(MIGRATIONS):
        raise DatabaseError(
            f"database {mask_url(engine.url)!r} has schema version {version}, newer than this code's "
            f"{len(MIGRATIONS)}: upgrade the code"
        )
    for v in range(version, len(MIGRATIONS)):
        with engine.begin() as conn:  # one transaction per step: a failure keeps version v intact
            MIGRATIONS[v](conn)
            _stamp(conn, v + 1)


def init_db(engine: Engine) -> None:
    """Create the tables of a fresh database, or migrate an older one to the current version."""
    try:
        _migrate(for_writes(engine))
    except exc.SQLAlchemyError as e:
        reason = str(getattr(e, "orig", None) or e).splitlines()[0]
        raise DatabaseError(f"cannot open database {mask_url(engine.url)!r}: {reason}") from e
