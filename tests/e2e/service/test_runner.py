"""Servers on one skill log, end to end: `experact serve` refusing to start changes nothing, and the
live servers' tests that take any database (tests/integration/service/test_runner.py) on PostgreSQL."""

from __future__ import annotations

import os
import socket
import subprocess
from pathlib import Path

import pytest

from db import Store
from tests.integration.service import test_runner as on_sqlite
from tests.support.cli import EXPERACT
from tests.support.databases import any_database_tests
from tests.support.live_log import a_running_episode_of_a_live_server, status_of

globals().update(any_database_tests(on_sqlite, {"db_url_any"}))  # again, on PostgreSQL


@pytest.fixture
def db_url_any(postgres_server):
    return postgres_server()


def serve(*args):
    return subprocess.run(
        [EXPERACT, "serve", "--no-viewer", *args],
        capture_output=True,
        text=True,
        timeout=180,
        env={**os.environ, "EXPERACT_API_TOKEN": ""},
    )


def test_a_serve_that_cannot_start_changes_nothing_in_the_log_and_says_why_in_a_line(tmp_path):
    db_url = f"sqlite:///{tmp_path / 'shared.db'}"
    _, episode = a_running_episode_of_a_live_server(db_url)
    store = Store(db_url)
    orphan = store.create_episode("open_drawer", "open the top drawer", "live")  # no owner: a gone server's
    store.close()
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        taken = serve("--untrained", "tiny", "--db", db_url, "--port", str(port))
    assert taken.returncode == 2 and "cannot listen on 127.0.0.1" in taken.stderr, taken.stderr
    assert "Traceback" not in taken.stderr and taken.stderr.count("error:") == 1

    damaged = tmp_path / "damaged.pt"
    damaged.write_bytes(Path(__file__).read_bytes()[:300])
    broken = serve("--checkpoint", str(damaged), "--db", db_url, "--port", "0")
    assert broken.returncode == 2 and "not a readable checkpoint" in broken.stderr, broken.stderr
    assert "Traceback" not in broken.stderr
    assert status_of(db_url, episode) == "running" and status_of(db_url, orphan) == "queued"
