import glob
import itertools
import os
import shutil
import socket
import subprocess
import sys
import tempfile

import pytest

# Three tiers, one marker each (registered in pyproject.toml); every test has exactly one:
#   unit         pure: no simulator episodes, no training beyond a few steps, no text encoder
#                (MiniLM, CLIP's tower), no subprocesses, servers or browsers; the whole tier well
#                under a minute (make test-fast)
#   integration  the simulator, tiny training runs, the text encoders, the app in process
#                (FastAPI's TestClient, the Viser viewer on a loopback port)
#   e2e          the `experact` command line as a subprocess, torchrun, uvicorn, a browser
#                (Playwright), a PostgreSQL server
# A module names its tier with `pytestmark = pytest.mark.<tier>`; a test of another tier carries its
# own mark, and a parameter may carry one too (db_url_any's PostgreSQL case is e2e). The nearest
# mark wins: parameter, then test, then class, then module. `make test` runs all three (CI).
TIERS = ("unit", "integration", "e2e")


def _tier_of(item) -> str:
    """The tier mark nearest to the test; a usage error for none, or two at one level."""
    callspec = getattr(item, "callspec", None)
    from_params = list(callspec.marks) if callspec is not None else []
    from_test = [m for m in item.own_markers if all(m is not p for p in from_params)]
    for marks in (from_params, from_test, *(node.own_markers for node in reversed(item.listchain()[:-1]))):
        names = sorted({m.name for m in marks if m.name in TIERS})
        if len(names) > 1:
            raise pytest.UsageError(f"{item.nodeid} is marked {' and '.join(names)}: a test has one tier")
        if names:
            return names[0]
    raise pytest.UsageError(
        f"{item.nodeid} has no tier: give its module `pytestmark = pytest.mark.unit` "
        "(or integration, or e2e), or the test its own mark"
    )


@pytest.hookimpl(tryfirst=True)  # before -m deselects, so that -m sees each test's one tier
def pytest_collection_modifyitems(config, items):
    tiers = [(item, _tier_of(item)) for item in items]
    for item, tier in tiers:  # the module's (or class's) mark moves down onto each of its tests
        for node in item.listchain():
            node.own_markers[:] = [m for m in node.own_markers if m.name not in TIERS]
        item.add_marker(tier)


EXPERACT = os.path.join(os.path.dirname(sys.executable), "experact")


@pytest.fixture(scope="session")
def experact():
    """The `experact` command line as a subprocess: experact(*args, timeout=300) -> CompletedProcess."""

    def run(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
        return subprocess.run([EXPERACT, *args], capture_output=True, text=True, timeout=timeout)

    return run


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
    return (
        os.path.dirname(found[-1])
        if found
        else (os.path.dirname(shutil.which("initdb")) if shutil.which("initdb") else None)
    )


@pytest.fixture(scope="session")
def postgres_server():
    """A real PostgreSQL server (Debian's `postgresql`) in a temporary folder, for this test session:
    initdb, pg_ctl start on a free loopback port, stopped and removed after. As root it runs as
    the `postgres` user (PostgreSQL refuses root). Yields a function giving a fresh database's URL."""
    binaries = _postgres_bin()
    if binaries is None:
        if REQUIRE_POSTGRES:
            pytest.fail(
                "PostgreSQL is required here (EXPERACT_REQUIRE_POSTGRES=1) but initdb is not installed"
            )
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
    run(
        os.path.join(binaries, "pg_ctl"),
        "-D",
        data,
        "-o",
        options,
        "-l",
        os.path.join(folder, "log"),
        "-w",
        "start",
    )
    base = f"postgresql+psycopg://postgres@127.0.0.1:{port}"
    counter = itertools.count()

    def new_database() -> str:
        import psycopg

        name = f"experact_{next(counter)}"
        with psycopg.connect(
            f"host=127.0.0.1 port={port} user=postgres dbname=postgres", autocommit=True
        ) as conn:
            conn.execute(f"CREATE DATABASE {name}")
        return f"{base}/{name}"

    try:
        yield new_database
    finally:
        subprocess.run(
            [*as_user, os.path.join(binaries, "pg_ctl"), "-D", data, "-m", "immediate", "stop"],
            capture_output=True,
            timeout=60,
        )
        shutil.rmtree(folder, ignore_errors=True)


@pytest.fixture(params=["sqlite", pytest.param("postgresql", marks=pytest.mark.e2e)])
def db_url_any(request, tmp_path):
    """The same test on a SQLite file (the test's own tier) and on a real PostgreSQL database (e2e)."""
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'experact.db'}"
    return request.getfixturevalue("postgres_server")()


def _tiny_checkpoint(path, seed: int, steps: int = 1):
    """A tiny agent's checkpoint as training writes one, with random weights (for what a served
    agent logs, not how well it acts)."""
    import torch

    from model.checkpoint import save_checkpoint
    from model.config import get_config
    from model.network import ExPerActNet
    from model.text import load_text_encoder

    config = get_config("tiny").with_ablation("multi_lang")
    torch.manual_seed(seed)
    encoder = load_text_encoder(config.model)
    return save_checkpoint(
        path,
        {
            "weights": ExPerActNet(config.model).state_dict(),
            "config": config.to_dict(),
            "text_encoder": encoder.identity.to_dict(),
            "provenance": {"steps": steps},
        },
    )


@pytest.fixture(scope="session")
def tiny_checkpoint():
    """`tiny_checkpoint(path, seed)`: write a random tiny agent's checkpoint there, return its path."""
    return _tiny_checkpoint
