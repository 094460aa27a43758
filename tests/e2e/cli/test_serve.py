"""`experact serve` refuses bad configuration with a sentence before it starts anything."""

import os
import subprocess

from tests.support.cli import EXPERACT


def serve(*args, env=None):
    return subprocess.run(
        [EXPERACT, "serve", "--no-viewer", *args],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, **(env or {})},
    )


def test_serve_refuses_a_public_bind_without_a_token_and_a_file_that_is_not_a_database(tmp_path):
    log = tmp_path / "refused.db"
    public = serve("--host", "0.0.0.0", "--db", f"sqlite:///{log}", env={"EXPERACT_API_TOKEN": ""})
    assert public.returncode == 2 and "EXPERACT_API_TOKEN" in public.stderr
    assert not log.exists()  # a refused start creates no skill log
    junk = tmp_path / "junk.db"
    junk.write_text("not a database")
    bad_db = serve("--db", f"sqlite:///{junk}")
    assert bad_db.returncode == 2 and "not a database" in bad_db.stderr
    assert junk.read_text() == "not a database"  # left as it was
    both = serve("--checkpoint", "x.pt", "--untrained", "tiny")
    assert both.returncode == 2 and "not both" in both.stderr
    unknown = serve("--untrained", "huge")
    assert unknown.returncode == 2 and "unknown config" in unknown.stderr
