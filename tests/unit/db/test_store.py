"""The store on a SQLite file and on a real PostgreSQL server (tests/conftest.py): atomic writes,
counts, filters, migration, errors, threads; SQLite's own settings on SQLite alone."""

import time
from concurrent.futures import ThreadPoolExecutor
from datetime import datetime, timedelta

import pytest
from sqlalchemy import inspect, text
from wordcloud import STOPWORDS

from db import DatabaseError, Lease, LeaseLostError, Store, instruction_words, make_engine, url_kind
from db import session as db_session
from db.models import Base, Run
from db.session import init_db

PNG = b"\x89PNG\r\n\x1a\nfake"
ACTION = {"position": [0.1, 0.2, 0.3], "quaternion": [0, 0, 0, 1], "gripper_open": True}


@pytest.fixture
def url(db_url_any):
    return db_url_any


@pytest.fixture
def sqlite_url(tmp_path):
    return f"sqlite:///{tmp_path / 'experact.db'}"


@pytest.fixture
def store(url):
    s = Store(url)
    yield s
    s.close()


def _step(store, ep, t, code, **kw):
    store.add_step(ep, t, code, False, ACTION, {"translation": 0.9}, {"code": code}, **kw)


def _scalar(url, sql):
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            return conn.execute(text(sql)).scalar()
    finally:
        engine.dispose()


def _rows(url, table):
    return _scalar(url, f"SELECT COUNT(*) FROM {table}")


def test_sqlite_pragmas(sqlite_url):
    store = Store(sqlite_url)
    with store.engine.connect() as conn:
        assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
        assert conn.exec_driver_sql("PRAGMA busy_timeout").scalar() == 5000
    assert store.kind == "sqlite" and url_kind("postgresql+psycopg://u:p@h/db") == "postgresql"
    store.close()


def test_foreign_keys_enforced_and_cascade(store, url):
    with pytest.raises(ValueError):
        store.create_episode("push_button", "push it", "live", run_id=999)
    ep = store.create_episode("push_button", "push it", "live")
    _step(store, ep, 0, 1, frames={"front": PNG})
    with store.engine.begin() as conn:
        conn.execute(text("DELETE FROM episodes WHERE id = :id"), {"id": ep})
    assert _rows(url, "steps") == 0 and _rows(url, "frames") == 0


def test_instruction_words():
    assert {"the", "on", "a"} <= STOPWORDS and "put" not in STOPWORDS
    words = instruction_words("Put the RED block, on the 2 green ones!")
    assert words == ["put", "red", "block", "2", "green", "ones"]
    assert instruction_words("Don't stack the red, red cube") == ["stack", "red", "red", "cube"]
    assert instruction_words("") == []


def test_step_with_code_counts_words_and_task(store):
    ep = store.create_episode("stack_blocks", "Stack the red block on the red one", "live")
    store.start_episode(ep)
    _step(
        store,
        ep,
        0,
        4,
        frames={"front": PNG, "wrist": PNG},
        phase="reach",
        scene=b"scene0",
        nearest="drawer#1",
    )
    _step(store, ep, 1, None)  # no code: no counts
    assert store.skill_words() == {4: {"red": 2, "block": 1, "one": 1, "stack": 1}}
    assert store.skill_words(4) == store.skill_words() and store.skill_words(5) == {}
    assert store.skill_tasks() == {4: {"stack_blocks": 1}}
    assert store.skill_examples(4) == ["Stack the red block on the red one"]
    assert store.get_frame(ep, 0, "wrist") == PNG and store.get_frame(ep, 1, "wrist") is None
    assert store.get_scene(ep, 0) == b"scene0" and store.get_scenes(ep) == [(0, b"scene0"), (1, None)]

    detail = store.get_episode(ep)
    assert detail["steps"] == 2 and detail["frame_ts"] == [0]
    assert detail["steps_detail"][0] == {
        "t": 0,
        "skill_code": 4,
        "forced": False,
        "action": ACTION,
        "confidences": {"translation": 0.9},
        "trace": {"code": 4},
        "phase": "reach",
        "nearest": "drawer#1",
    }
    usage = store.skill_usage()[4]
    assert usage["ends_nearest"] == {"drawer#1": 1} and usage["ends_nearest_known"] == 1
    assert [s["t"] for s in store.get_steps_after(ep, 0)] == [1]
    assert "steps_detail" not in store.get_episode(ep, with_steps=False)
    assert store.get_episode(12345) is None


def test_failed_add_step_leaves_nothing(store, url):
    ep = store.create_episode("push_button", "push the maroon button", "live")
    _step(store, ep, 0, 1)
    with pytest.raises(ValueError):  # duplicate t
        _step(store, ep, 0, 2)
    store.add_frames(ep, 1, {"front": PNG})
    with pytest.raises(ValueError):  # the step and counts are written, then its frame collides
        _step(store, ep, 1, 3, frames={"front": PNG})
    with pytest.raises(TypeError):  # a frame that is not bytes
        _step(store, ep, 2, 3, frames={"front": PNG, "wrist": "not a png"})
    with pytest.raises(KeyError):
        _step(store, 999, 0, 3)
    assert _rows(url, "steps") == 1 and _rows(url, "frames") == 1
    assert store.skill_words() == {1: {"push": 1, "maroon": 1, "button": 1}}
    assert store.skill_tasks() == {1: {"push_button": 1}}


def test_list_filters_and_pagination(store):
    ids = []
    for i in range(7):
        task = "open_drawer" if i % 2 else "push_button"
        ids.append(store.create_episode(task, f"do {i}", "eval" if i < 5 else "live", variation=i, seed=i))
        store.start_episode(ids[-1])
        store.finish_episode(ids[-1], success=i % 3 == 0, failure=None if i % 3 == 0 else "timeout")
    total, items = store.list_episodes()
    assert total == 7 and [e["id"] for e in items] == ids[::-1]
    assert store.list_episodes(task="open_drawer")[0] == 3
    assert store.list_episodes(source="live")[0] == 2 and store.count_episodes("live") == 2
    assert {e["id"] for e in store.list_episodes(success=True)[1]} == {ids[0], ids[3], ids[6]}
    assert store.list_episodes(success=False, task="push_button")[0] == 2  # i = 2, 4
    total, page = store.list_episodes(limit=3, offset=3)
    assert total == 7 and [e["id"] for e in page] == ids[3:0:-1]
    assert store.list_episodes(status="queued") == (0, [])
    assert set(items[0]) >= {
        "id",
        "task",
        "variation",
        "seed",
        "instruction",
        "source",
        "status",
        "success",
        "failure",
        "forced_code",
        "steps",
        "created_at",
        "started_at",
        "finished_at",
        "seconds",
        "max_steps",
        "run_id",
    }


def test_validation(store):
    with pytest.raises(ValueError):
        store.create_episode("t", "i", "web")
    with pytest.raises(ValueError):
        store.create_episode("t", "i", "live", status="done")
    with pytest.raises(ValueError):
        store.finish_episode(store.create_episode("t", "i", "live"), True, None, status="queued")


def test_finish_computes_seconds_and_iso_utc(store):
    ep = store.create_episode("push_button", "push", "live", max_steps=25, forced_code=3)
    queued = store.get_episode(ep)
    assert queued["status"] == "queued" and queued["started_at"] is None and queued["seconds"] is None
    store.start_episode(ep)
    store.finish_episode(ep, success=False, failure="timeout")
    e = store.get_episode(ep)
    assert e["status"] == "finished" and e["success"] is False and e["failure"] == "timeout"
    assert e["created_at"].endswith("+00:00") and e["max_steps"] == 25 and e["forced_code"] == 3
    elapsed = datetime.fromisoformat(e["finished_at"]) - datetime.fromisoformat(e["started_at"])
    assert e["seconds"] == pytest.approx(elapsed.total_seconds()) and e["seconds"] >= 0
    crashed = store.create_episode("push_button", "push", "live")
    store.finish_episode(crashed, None, "crash: boom", status="failed")
    assert store.get_episode(crashed)["status"] == "failed" and store.get_episode(crashed)["seconds"] is None


def test_a_new_server_fails_only_the_episodes_of_servers_that_are_gone(url):
    store = Store(url)
    legacy = store.create_episode("a", "x", "live")  # from before servers were recorded: no owner
    first = store.register_server("lab-1", 101)
    queued = store.create_episode("a", "x", "live", server_id=first.server_id)
    running = store.create_episode("a", "x", "live", server_id=first.server_id)
    store.start_episode(running, lease=first)
    done = store.create_episode("a", "x", "live", server_id=first.server_id)
    store.finish_episode(done, True, None)

    second = Store(url)  # another server on the same log while the first still beats
    me = second.register_server("lab-2", 202)
    assert second.mark_interrupted(me, stale_after_s=30) == 1  # only the ownerless one
    assert second.get_episode(legacy)["status"] == "failed"
    assert {store.get_episode(e)["status"] for e in (queued, running)} == {"queued", "running"}

    time.sleep(0.05)
    second.beat(me)
    assert second.mark_interrupted(me, stale_after_s=0.02) == 2  # the first stopped beating: it is gone
    for ep in (queued, running):
        e = second.get_episode(ep)
        assert e["status"] == "failed" and e["failure"] == "server_restart" and e["finished_at"]
    assert second.get_episode(running)["seconds"] >= 0 and second.get_episode(queued)["seconds"] is None
    assert second.get_episode(done)["status"] == "finished"
    assert second.mark_interrupted(me, stale_after_s=0.02) == 0
    store.close()

    mine = second.create_episode("a", "x", "live", server_id=me.server_id)
    assert second.retire_server(me) == 1  # a clean stop fails what it still had, at once
    e = second.get_episode(mine)
    assert e["failure"] == "server_stopped" and e["finished_at"]
    second.close()


def test_an_episode_is_written_only_while_its_server_holds_the_lease(url):
    """A paused server whose peer swept it cannot undo the peer's verdict, nor write as a new server
    that got its id: every write of an episode checks the lease in the same statement."""
    store, peer = Store(url), Store(url)
    paused = store.register_server("lab-1", 101)
    episode = store.create_episode("a", "open the drawer", "live", server_id=paused.server_id)
    store.start_episode(episode, lease=paused)
    store.add_step(episode, 0, 3, False, {"position": [0, 0, 1]}, {}, {}, lease=paused)
    time.sleep(0.05)
    me = peer.register_server("lab-2", 202)
    started = datetime.fromisoformat(store.get_episode(episode)["started_at"])
    assert peer.mark_interrupted(me, stale_after_s=0.02) == 1  # lab-1 went silent: its episode fails
    swept = peer.get_episode(episode)
    assert swept["status"] == "failed" and swept["failure"] == "server_restart"
    # timed to lab-1's last beat (its registration here), not to the sweep
    assert datetime.fromisoformat(swept["finished_at"]) - started < timedelta(seconds=0.05)
    for write in (
        lambda: store.add_step(episode, 1, 3, False, {"position": [0, 0, 1]}, {}, {}, lease=paused),
        lambda: store.add_frames(episode, 1, {"front": b"png"}, lease=paused),
        lambda: store.finish_episode(episode, True, None, lease=paused),
        lambda: store.start_episode(episode, lease=paused),
    ):
        with pytest.raises(LeaseLostError, match=f"episode {episode} is no longer this server's"):
            write()
    after = store.get_episode(episode)
    assert (after["status"], after["failure"], after["steps"]) == ("failed", "server_restart", 1)
    assert store.beat(paused) is False and peer.beat(me) is True  # the paused one learns it is gone
    assert store.retire_server(paused) == 0  # and stopping fails nothing of anyone's
    with pytest.raises(LeaseLostError, match="cannot queue episodes"):  # nor can it queue one
        store.create_episode("a", "x", "live", lease=paused)
    reused = Lease(paused.server_id, "not-the-token")  # its id given again: the token tells them apart
    other = peer.create_episode("a", "x", "live", server_id=me.server_id)
    with pytest.raises(LeaseLostError):
        store.start_episode(other, lease=reused)
    peer.start_episode(other, lease=me)
    peer.finish_episode(other, True, None, lease=me)
    assert peer.get_episode(other)["status"] == "finished"
    store.close(), peer.close()


def test_runs_and_predictions(store):
    run = store.ensure_run("cpu-multi_lang", "runs/a.pt", {"fingerprint": "abc"})
    assert store.ensure_run("cpu-multi_lang", "runs/b.pt", {"fingerprint": "def"}) == run
    assert store.ensure_run("other", "runs/c.pt", {}) != run
    store.add_prediction("open the top drawer", 2, ACTION, {"code": 2}, 41.0, run_id=run, task="open_drawer")
    store.add_prediction("close the drawer", 2, ACTION, {"code": 2}, 40.0)
    store.add_prediction("anything", None, ACTION, {}, 40.0)
    assert store.count_predictions() == 3
    assert store.skill_words(2) == {2: {"drawer": 2, "close": 1, "open": 1, "top": 1}}
    assert store.skill_tasks() == {2: {"open_drawer": 1}}
    assert store.skill_examples(2) == ["close the drawer", "open the top drawer"]
    assert store.skill_examples(2, limit=1) == ["close the drawer"]


def _version(url):
    return _scalar(url, "SELECT version FROM schema_version")


def _columns(url, table):
    engine = make_engine(url)
    try:
        return {c["name"] for c in inspect(engine).get_columns(table)}
    finally:
        engine.dispose()


def test_reopen_keeps_data(url):
    store = Store(url)
    ep = store.create_episode("push_button", "push", "live")
    _step(store, ep, 0, 1)
    store.close()
    store = Store(url)
    assert store.get_episode(ep)["steps"] == 1 and store.skill_words() == {1: {"push": 1}}
    assert _version(url) == len(db_session.MIGRATIONS) == 6
    store.close()


def test_a_version_1_log_gains_servers_and_keeps_its_episodes(sqlite_url):
    url = sqlite_url  # version 1's DDL as SQLite wrote it
    engine = make_engine(url)  # version 1: the episodes table before servers owned them
    others = [
        t for t in Base.metadata.sorted_tables if t.name not in ("episodes", "servers", "schema_version")
    ]
    with engine.begin() as conn:
        Base.metadata.create_all(conn, tables=others)
        conn.exec_driver_sql(
            "CREATE TABLE episodes (id INTEGER PRIMARY KEY, run_id INTEGER, task VARCHAR NOT NULL, "
            "variation INTEGER, seed INTEGER, instruction TEXT NOT NULL, source VARCHAR NOT NULL, "
            "status VARCHAR NOT NULL, success BOOLEAN, failure TEXT, forced_code INTEGER, "
            "max_steps INTEGER, created_at DATETIME, started_at DATETIME, finished_at DATETIME, "
            "seconds FLOAT)"
        )
        conn.exec_driver_sql(
            "INSERT INTO episodes (task, instruction, source, status) VALUES ('a', 'x', 'live', 'running')"
        )
        conn.exec_driver_sql("CREATE TABLE schema_version (version INTEGER NOT NULL PRIMARY KEY)")
        conn.exec_driver_sql("INSERT INTO schema_version VALUES (1)")
    engine.dispose()
    store = Store(url)
    assert (
        _version(url) == len(db_session.MIGRATIONS)
        and "server_id" in _columns(url, "episodes")
        and "token" in _columns(url, "servers")
    )
    server = store.register_server("lab", 1)
    assert store.mark_interrupted(server) == 1 and store.get_episode(1)["status"] == "failed"
    store.close()


def test_a_version_2_log_gets_its_counts_per_source_rebuilt_from_its_steps(sqlite_url):
    url = sqlite_url  # version 2's DDL as SQLite wrote it: counts without a source, predictions unforced
    engine = make_engine(url)
    old = ("skill_words", "skill_tasks", "predictions", "schema_version")
    with engine.begin() as conn:
        Base.metadata.create_all(conn, tables=[t for t in Base.metadata.sorted_tables if t.name not in old])
        conn.exec_driver_sql(
            "CREATE TABLE predictions (id INTEGER PRIMARY KEY, run_id INTEGER, instruction TEXT NOT "
            "NULL, skill_code INTEGER, action JSON NOT NULL, trace JSON NOT NULL, latency_ms FLOAT "
            "NOT NULL, created_at DATETIME)"
        )
        conn.exec_driver_sql(
            "CREATE TABLE skill_words (code INTEGER NOT NULL, word VARCHAR NOT NULL, count INTEGER "
            "NOT NULL, PRIMARY KEY (code, word))"
        )
        conn.exec_driver_sql(
            "CREATE TABLE skill_tasks (code INTEGER NOT NULL, task VARCHAR NOT NULL, count INTEGER "
            "NOT NULL, PRIMARY KEY (code, task))"
        )
        conn.exec_driver_sql("CREATE TABLE schema_version (version INTEGER NOT NULL PRIMARY KEY)")
        conn.exec_driver_sql("INSERT INTO schema_version VALUES (2)")
        conn.exec_driver_sql(
            "INSERT INTO episodes (id, task, instruction, source, status, created_at) VALUES "
            "(1, 'open_drawer', 'open the top drawer', 'live', 'finished', '2026-12-01 00:00:00'), "
            "(2, 'open_drawer', 'open the bottom drawer', 'eval', 'finished', '2026-12-01 00:00:00')"
        )
        conn.exec_driver_sql(
            "INSERT INTO steps (episode_id, t, skill_code, forced, action, confidences, trace) VALUES "
            "(1, 0, 3, 0, '{}', '{}', '{}'), (1, 1, 3, 1, '{}', '{}', '{}'), "
            "(2, 0, 3, 0, '{}', '{}', '{}')"
        )
        conn.exec_driver_sql(
            "INSERT INTO predictions (instruction, skill_code, action, trace, latency_ms) VALUES "
            "('turn the tap', 3, '{}', '{}', 1.0)"
        )
        # the old totals: the two unforced steps, and the prediction (named task turn_tap)
        conn.exec_driver_sql(
            "INSERT INTO skill_words VALUES (3, 'open', 2), (3, 'drawer', 2), (3, 'top', 1), "
            "(3, 'bottom', 1), (3, 'turn', 1), (3, 'tap', 1)"
        )
        conn.exec_driver_sql("INSERT INTO skill_tasks VALUES (3, 'open_drawer', 2), (3, 'turn_tap', 1)")
    engine.dispose()
    store = Store(url)
    assert _version(url) == len(db_session.MIGRATIONS) and {"forced", "task"} <= _columns(url, "predictions")
    assert store.skill_words(sources=("live",)) == {3: {"drawer": 1, "open": 1, "top": 1}}
    assert store.skill_words(sources=("eval",)) == {3: {"bottom": 1, "drawer": 1, "open": 1}}
    assert store.skill_words(sources=("predict",)) == {3: {"tap": 1, "turn": 1}}
    assert store.skill_tasks() == {3: {"open_drawer": 2, "turn_tap": 1}}
    assert store.skill_tasks(sources=("predict",)) == {
        3: {"turn_tap": 1}
    }  # what the totals held beyond the steps
    assert store.skill_words()[3] == {"open": 2, "drawer": 2, "top": 1, "bottom": 1, "turn": 1, "tap": 1}
    store.close()


def test_counts_are_kept_per_source_and_a_forced_prediction_counts_nothing(url):
    store = Store(url)
    action = {"position": [0, 0, 0], "quaternion": [0, 0, 0, 1], "gripper_open": True}
    store.record_episode(
        "turn_tap", "turn the tap", "eval", [{"t": 0, "skill_code": 1, "action": action}], True, None, 1.0
    )
    store.add_prediction("turn the left tap", 1, action, {}, 1.0, task="turn_tap")
    store.add_prediction("turn the right tap", 1, action, {}, 1.0, task="turn_tap", forced=True)
    assert store.skill_words(sources=("eval",)) == {1: {"turn": 1, "tap": 1}}
    assert store.skill_words(sources=("predict",)) == {1: {"turn": 1, "left": 1, "tap": 1}}
    assert store.skill_tasks() == {1: {"turn_tap": 2}}
    assert "right" not in store.skill_words()[1]  # the forced one
    assert store.skill_examples(1, sources=("eval",)) == ["turn the tap"]
    assert store.skill_examples(1, sources=("predict",)) == ["turn the left tap"]
    with pytest.raises(ValueError, match="source"):
        store.skill_words(sources=("elsewhere",))
    store.close()


def test_a_version_3_log_gets_its_counts_per_run_rebuilt(sqlite_url):
    url = sqlite_url  # version 3's DDL as SQLite wrote it: counts per source, not per run
    engine = make_engine(url)
    old = ("skill_words", "skill_tasks", "schema_version")
    with engine.begin() as conn:
        Base.metadata.create_all(conn, tables=[t for t in Base.metadata.sorted_tables if t.name not in old])
        conn.exec_driver_sql(
            "CREATE TABLE skill_words (code INTEGER NOT NULL, word VARCHAR NOT NULL, source VARCHAR "
            "NOT NULL, count INTEGER NOT NULL, PRIMARY KEY (code, word, source))"
        )
        conn.exec_driver_sql(
            "CREATE TABLE skill_tasks (code INTEGER NOT NULL, task VARCHAR NOT NULL, source VARCHAR "
            "NOT NULL, count INTEGER NOT NULL, PRIMARY KEY (code, task, source))"
        )
        conn.exec_driver_sql("CREATE TABLE schema_version (version INTEGER NOT NULL PRIMARY KEY)")
        conn.exec_driver_sql("INSERT INTO schema_version VALUES (3)")
        conn.exec_driver_sql(
            "INSERT INTO runs (id, name, checkpoint, identity, created_at) VALUES "
            "(1, 'a', 'a.pt', '{}', '2026-12-01 00:00:00'), "
            "(2, 'b', 'b.pt', '{}', '2026-12-01 00:00:00')"
        )
        conn.exec_driver_sql(
            "INSERT INTO episodes (id, run_id, task, instruction, source, status, created_at) VALUES "
            "(1, 1, 'open_drawer', 'open the top drawer', 'live', 'finished', '2026-12-01 00:00:00'), "
            "(2, 2, 'open_drawer', 'open the bottom drawer', 'live', 'finished', '2026-12-01 00:00:00')"
        )
        conn.exec_driver_sql(
            "INSERT INTO steps (episode_id, t, skill_code, forced, action, confidences, trace) VALUES "
            "(1, 0, 3, 0, '{}', '{}', '{}'), (2, 0, 3, 0, '{}', '{}', '{}')"
        )
        conn.exec_driver_sql(
            "INSERT INTO predictions (run_id, instruction, skill_code, action, trace, latency_ms, "
            "forced, task, created_at) VALUES (2, 'turn the tap', 3, '{}', '{}', 1.0, 0, 'turn_tap', "
            "'2026-12-01 00:00:00')"
        )
        # the old totals: both steps, the prediction, and one older 'light' count with no step behind it
        conn.exec_driver_sql(
            "INSERT INTO skill_words VALUES (3, 'open', 'live', 2), (3, 'drawer', 'live', 2), "
            "(3, 'top', 'live', 1), (3, 'bottom', 'live', 1), (3, 'turn', 'predict', 1), "
            "(3, 'tap', 'predict', 1), (3, 'light', 'predict', 1)"
        )
        conn.exec_driver_sql(
            "INSERT INTO skill_tasks VALUES (3, 'open_drawer', 'live', 2), (3, 'turn_tap', 'predict', 1)"
        )
    engine.dispose()
    store = Store(url)
    assert _version(url) == len(db_session.MIGRATIONS)
    assert store.skill_words(runs=(1,)) == {3: {"drawer": 1, "open": 1, "top": 1}}
    assert store.skill_words(runs=(2,)) == {3: {"bottom": 1, "drawer": 1, "open": 1, "tap": 1, "turn": 1}}
    assert store.skill_words()[3] == {
        "open": 2,
        "drawer": 2,
        "top": 1,
        "bottom": 1,
        "turn": 1,
        "tap": 1,
        "light": 1,
    }  # no total shrinks
    assert store.skill_tasks(runs=(2,)) == {3: {"open_drawer": 1, "turn_tap": 1}}
    store.close()


def test_counts_usage_examples_and_episodes_are_kept_per_run(url):
    store = Store(url)
    action = {"position": [0, 0, 0.9], "quaternion": [0, 0, 0, 1], "gripper_open": True}
    a = store.ensure_run("agent a", "a.pt", {"sha256": "aa"})
    b = store.ensure_run("agent b", "b.pt", {"sha256": "bb"})
    store.ensure_run("agent a, evaluated", "a.pt", {"sha256": "aa"})
    store.record_episode(
        "turn_tap",
        "turn the left tap",
        "eval",
        [{"t": 0, "skill_code": 1, "action": action}],
        True,
        None,
        1.0,
        run_id=a,
    )
    store.record_episode(
        "turn_tap",
        "turn the right tap",
        "eval",
        [{"t": 0, "skill_code": 1, "action": action}],
        True,
        None,
        1.0,
        run_id=b,
    )
    store.add_prediction("open the drawer", 1, action, {}, 1.0, run_id=b, task="open_drawer")
    assert store.runs_of_checkpoint("aa") == (a, a + 2) and store.runs_of_checkpoint("cc") == ()
    assert store.skill_words(runs=(a,)) == {1: {"turn": 1, "left": 1, "tap": 1}}
    assert set(store.skill_words(runs=(b,))[1]) == {"turn", "right", "tap", "open", "drawer"}
    assert store.skill_tasks(runs=(a,)) == {1: {"turn_tap": 1}}
    assert store.skill_usage(runs=(a,))[1]["episodes"] == 1 and store.skill_usage()[1]["episodes"] == 2
    assert store.skill_examples(1, runs=(a,)) == ["turn the left tap"]
    assert store.list_episodes(runs=(b,))[0] == 1 and store.list_episodes(runs=())[0] == 0
    store.close()


def test_migrates_version_0_database(url):
    engine = make_engine(url)  # a database from before versioning: only some tables, no version
    Run.__table__.create(engine)
    with engine.begin() as conn:
        conn.execute(Run.__table__.insert().values(name="old", checkpoint="c.pt", identity={}))
    engine.dispose()
    store = Store(url)
    assert _version(url) == len(db_session.MIGRATIONS)
    assert store.ensure_run("old", "c.pt", {}) == 1
    assert store.create_episode("push_button", "push", "live") == 1
    store.close()


def test_migrations_apply_in_order_each_atomic(url, monkeypatch):
    Store(url).close()  # a version-4 database
    calls = []

    def add_note(conn):
        calls.append(5)
        conn.exec_driver_sql("ALTER TABLE runs ADD COLUMN note TEXT")

    def broken(conn):
        calls.append(6)
        conn.exec_driver_sql("ALTER TABLE runs ADD COLUMN other TEXT")
        raise RuntimeError("migration bug")

    monkeypatch.setattr(db_session, "MIGRATIONS", [*db_session.MIGRATIONS, add_note, broken])
    engine = make_engine(url)
    with pytest.raises(RuntimeError):
        init_db(engine)
    engine.dispose()
    assert calls == [5, 6] and _version(url) == 7  # the current 6, then add_note
    assert "note" in _columns(url, "runs") and "other" not in _columns(url, "runs")  # step 6 rolled back

    monkeypatch.setattr(db_session, "MIGRATIONS", db_session.MIGRATIONS[:1])
    with pytest.raises(DatabaseError, match="newer"):
        Store(url)


def test_non_database_file_raises(tmp_path):
    path = tmp_path / "notes.txt"
    path.write_bytes(b"this is not a database\n" * 200)
    with pytest.raises(DatabaseError, match="notes.txt.*not a database"):
        Store(f"sqlite:///{path}")
    with pytest.raises(DatabaseError, match="unable to open"):
        Store(f"sqlite:///{tmp_path / 'missing' / 'x.db'}")
    with pytest.raises(DatabaseError, match="malformed database URL"):
        Store("not a url")
    with pytest.raises(DatabaseError) as info:
        Store("nosuchdb://user:hunter2@localhost/x")
    assert "hunter2" not in str(info.value) and "***" in str(info.value)


def test_concurrent_predictions_all_land(store):

    def work(i):
        for _ in range(20):
            code = i % 3
            store.add_prediction(f"push button {i}", code, ACTION, {"code": code}, 1.0, task="push_button")

    with ThreadPoolExecutor(8) as pool:
        list(pool.map(work, range(8)))  # re-raises here any worker's exception
    assert store.count_predictions() == 160
    assert sum(words["push"] for words in store.skill_words().values()) == 160
    assert sum(tasks["push_button"] for tasks in store.skill_tasks().values()) == 160


def test_forced_codes_are_not_counted_as_the_agents_choice(store):
    ep = store.create_episode("turn_tap", "turn the left tap", "live", forced_code=2)
    store.add_step(ep, 0, 2, True, ACTION, {}, {})
    assert store.skill_words() == {} and store.skill_tasks() == {}
    store.record_episode(
        "turn_tap",
        "turn the left tap",
        "eval",
        [{"t": 0, "skill_code": 2, "forced": True, "action": ACTION}],
        False,
        "max_steps",
        1.0,
    )
    assert store.skill_words() == {}
    store.add_step(ep, 1, 3, False, ACTION, {}, {})
    assert store.skill_words() == {3: {"turn": 1, "left": 1, "tap": 1}}


def test_a_codes_usage_counts_its_episode_steps_and_what_their_actions_do(url):
    store = Store(url)
    closing = {"position": [0.0, 0.0, 0.8], "quaternion": [0, 0, 0, 1], "gripper_open": False}
    opening = {"position": [0.0, 0.0, 1.0], "quaternion": [0, 0, 0, 1], "gripper_open": True}
    steps = [
        {"t": 0, "skill_code": 2, "action": opening, "phase": "approach", "nearest": "drawer#2"},
        {"t": 1, "skill_code": 2, "action": closing, "phase": "grasp"},  # a step that kept no part
        {"t": 2, "skill_code": 2, "action": closing, "phase": "grasp", "forced": True},
    ]  # not its own choice
    store.record_episode("open_drawer", "open the top drawer", "eval", steps, True, None, 1.0)
    store.record_episode("open_drawer", "open the top drawer", "live", steps[:1], True, None, 1.0)
    usage = store.skill_usage()[2]
    assert usage == {
        "steps": 3,
        "episodes": 2,
        "phases": {"approach": 2, "grasp": 1},
        "step_index": {0: 2, 1: 1},
        "closes_gripper": round(1 / 3, 3),
        "mean_height_m": round((1.0 + 0.8 + 1.0) / 3, 4),
        "ends_nearest": {"drawer#2": 2},
        "ends_nearest_known": 2,
    }
    assert (
        store.skill_usage(sources=("live",))[2]["steps"] == 1
        and store.skill_usage(sources=("predict",)) == {}
    )
    store.close()
