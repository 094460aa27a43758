import glob
import itertools
import os
import shutil
import socket
import subprocess
import tempfile

import pytest

ARTIFACTS = os.path.join(os.path.dirname(__file__), "..", "artifacts")
# .ci/run sets this: there the PostgreSQL tests must run, never skip for want of a server
REQUIRE_POSTGRES = os.environ.get("EXPERACT_REQUIRE_POSTGRES") == "1"


@pytest.fixture(scope="session")
def artifacts_dir():
    path = os.path.abspath(ARTIFACTS)
    os.makedirs(path, exist_ok=True)
    return path


def _postgres_bin() -> str | None:
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"))
    return os.path.dirname(found[-1]) if found else (os.path.dirname(shutil.which("initdb")) if shutil.which("initdb") else None)


@pytest.fixture(scope="session")
def postgres_server():
    """A real PostgreSQL server (Debian's `postgresql`) in a temporary folder, for this test session:
    initdb, pg_ctl start on a free loopback port, stopped and removed after. As root it runs as
    the `postgres` user (PostgreSQL refuses root). Yields a function giving a fresh database's URL."""
    binaries = _postgres_bin()
    if binaries is None:
        if REQUIRE_POSTGRES:
            pytest.fail("PostgreSQL is required here (EXPERACT_REQUIRE_POSTGRES=1) but initdb is not installed")
        pytest.skip("PostgreSQL is not installed (apt-get install postgresql); .ci/run installs it")
    pytest.importorskip("psycopg")
    folder = tempfile.mkdtemp(prefix="experact-pg-")
    as_user: list[str] = []
    if os.geteuid() == 0:
        shutil.chown(folder, "postgres", "postgres")
        as_user = ["runuser", "-u", "postgres", "--"]
    data = os.path.join(folder, "data")
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]

    def run(*command):
        subprocess.run([*as_user, *command], check=True, capture_output=True, timeout=120)

    run(os.path.join(binaries, "initdb"), "-D", data, "-U", "postgres", "--auth=trust", "-E", "UTF8")
    options = f"-p {port} -c listen_addresses=127.0.0.1 -k {folder} -c fsync=off"
    run(os.path.join(binaries, "pg_ctl"), "-D", data, "-o", options, "-l", os.path.join(folder, "log"), "-w", "start")
    base = f"postgresql+psycopg://postgres@127.0.0.1:{port}"
    counter = itertools.count()

    def new_database() -> str:
        import psycopg

        name = f"experact_{next(counter)}"
        with psycopg.connect(f"host=127.0.0.1 port={port} user=postgres dbname=postgres", autocommit=True) as conn:
            conn.execute(f"CREATE DATABASE {name}")
        return f"{base}/{name}"

    try:
        yield new_database
    finally:
        subprocess.run([*as_user, os.path.join(binaries, "pg_ctl"), "-D", data, "-m", "immediate", "stop"],
                       capture_output=True, timeout=60)
        shutil.rmtree(folder, ignore_errors=True)


@pytest.fixture(params=["sqlite", "postgresql"])
def db_url_any(request, tmp_path):
    """The same test on a SQLite file and on a real PostgreSQL database."""
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'experact.db'}"
    return request.getfixturevalue("postgres_server")()
