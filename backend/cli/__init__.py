"""The `experact` command line. Thin: each command parses, validates, calls the library, prints.

One module per command group (data, training, evaluate, lab, bench, serve); `common` holds what they share.
"""

from __future__ import annotations

import sys

import typer

app = typer.Typer(
    help="Ex-PerAct workbench: the PyBullet task suite, demos, training, closed-loop evaluation, "
    "and the dashboard.",
    no_args_is_help=True,
    add_completion=False,
)
bench_app = typer.Typer(
    help="The project's benchmarks (run on demand; they print figures, not pass/fail).", no_args_is_help=True
)
app.add_typer(bench_app, name="bench")

# the command groups register themselves on `app` (imported after it exists, in --help's order)
from backend.cli import bench, data, evaluate, lab, serve, training  # noqa: E402,F401


def main() -> None:  # pragma: no cover - the console entry point
    try:
        app()
    except BrokenPipeError:
        sys.exit(0)
