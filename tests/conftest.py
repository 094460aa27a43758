import glob
import itertools
import os
import shutil
import socket
import subprocess
import tempfile

import pytest

# Two tiers. The slow one: the modules that train, evaluate, serve, collect or drive a browser, and
# single tests of a few seconds and more (measured with --durations=0 on the 2-core machine).
# `pytest -m "not slow"` (make test-unit) is the unit tier, under a minute; `make test` runs both.
SLOW_MODULES = {
    "tests/backend/test_analysis.py", "tests/backend/test_api.py", "tests/backend/test_api_load.py",
    "tests/backend/test_cli_serve.py", "tests/backend/test_cli_sim.py", "tests/backend/test_diagnostics.py",
    "tests/backend/test_evaluation.py", "tests/backend/test_grounding_levels.py", "tests/backend/test_recipe.py",
    "tests/backend/test_replay.py", "tests/backend/test_servers.py", "tests/backend/test_shipped_agent.py",
    "tests/e2e/test_pages.py", "tests/e2e/test_viewer_browser.py", "tests/model/test_ddp.py",
    "tests/model/test_train_agent.py",
}
SLOW_TESTS = {
    "tests/sim/test_tasks.py::" + name for name in (
        "test_every_stack_blocks_variation_finishes_within_25_keyframes",
        "test_expert_solves_several_seeds_and_check_is_false_at_reset",
        "test_half_an_expert_does_not_count_as_success",
        "test_the_partner_search_skips_only_variations_that_cannot_share_the_scene",
        "test_a_two_colour_layout_has_a_partner_naming_the_other_colour")
} | {
    "tests/model/test_policy.py::test_timestep_embedding_starts_as_the_policy_without_it_and_tells_apart_look_alike_inputs",
    "tests/model/test_policy.py::test_offset_head_starts_at_the_voxel_centre_and_learns_where_in_the_voxel_the_target_is",
    "tests/model/test_policy.py::test_hover_head_learns_how_high_above_the_voxel_to_act",
    "tests/sim/test_demos.py::test_same_seed_gives_an_identical_demo",
    "tests/model/test_colors.py::test_a_demo_records_where_each_nameable_colour_is_painted",
    "tests/sim/test_motion.py::test_a_plan_is_the_same_for_the_same_seed",
}


def pytest_collection_modifyitems(config, items):
    for item in items:
        module = item.nodeid.split("::")[0]
        if module in SLOW_MODULES or f"{module}::{item.originalname or item.name}" in SLOW_TESTS:
            item.add_marker(pytest.mark.slow)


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
