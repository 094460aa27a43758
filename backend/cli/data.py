"""Demos and the task suite: `experact tasks`, `experact collect`."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from backend.cli import app
from backend.cli.common import JSON_HELP, fail, tasks_or_fail


@app.command()
def tasks(as_json: bool = typer.Option(False, "--json", help=JSON_HELP)) -> None:
    """List the tasks, their variation counts and instruction templates."""
    from sim.tasks import TASK_NAMES, get_task

    rows = []
    for name in TASK_NAMES:
        task = get_task(name)
        rows.append({"name": name, "variations": task.variation_count(), "templates": list(task.templates)})
    if as_json:
        print(json.dumps(rows, indent=2))
        return
    for row in rows:
        typer.secho(f"{row['name']}  ({row['variations']} variations)", bold=True)
        for template in row["templates"]:
            print(f"    {template}")


@app.command()
def collect(
    tasks: str = typer.Option("all", help="'all' or comma-separated task names."),
    demos: int = typer.Option(10, min=1, help="Demos per task."),
    first: int = typer.Option(
        0,
        min=0,
        help="Index (= seed) of each task's first demo: e.g. --first 10 for "
        "held-out demos of a model trained on the default 10.",
    ),
    out: Path = typer.Option(..., help="Dataset root; one folder per episode is written under it."),
    workers: int = typer.Option(2, min=1, help="Parallel simulator processes."),
    image_size: int = typer.Option(128, min=16, max=512, help="Camera resolution (square)."),
    frame_every: int = typer.Option(10, min=1, help="Also render every k-th step (keyframes always)."),
    variation: int = typer.Option(
        None, help="Use this variation for every demo (default: each seed draws one)."
    ),
    partners: int = typer.Option(
        0,
        min=0,
        help="Also record each layout with up to this many other variations "
        "that leave its scene unchanged (the other drawers of the same "
        "cabinet): demos that differ only in the instruction.",
    ),
    as_json: bool = typer.Option(False, "--json", help=JSON_HELP),
) -> None:
    """Record scripted-expert demos (resumable: complete episodes already under OUT are kept)."""
    from sim.collect import check_indices
    from sim.collect import collect as run_collect
    from sim.tasks import get_task

    names = tasks_or_fail(tasks)
    try:
        check_indices(first, demos)
    except ValueError as exc:
        fail(f"--first/--demos: {exc}")
    if variation is not None:
        for name in names:
            try:
                get_task(name).check_variation(variation)
            except ValueError as exc:
                fail(str(exc))
    if out.exists() and not out.is_dir():
        fail(f"--out {out} exists and is not a directory")
    results = run_collect(
        names,
        demos,
        str(out),
        workers=workers,
        image_size=image_size,
        frame_every=frame_every,
        progress=not as_json,
        variation=variation,
        first=first,
        partners=partners,
    )
    failed = [r for r in results if r.path is None]
    summary = {
        "out": str(out),
        "collected": sum(1 for r in results if r.path and not r.skipped),
        "skipped_existing": sum(1 for r in results if r.skipped),
        "failed": [{"task": r.task, "index": r.index, "error": r.error} for r in failed],
        "episodes": [
            {
                "task": r.task,
                "index": r.index,
                "seed": r.seed,
                "path": r.path,
                "attempts": r.attempts,
                "partners": r.partners or [],
            }
            for r in results
            if r.path
        ],
        "partners": sum(len(r.partners or []) for r in results),
    }
    if as_json:
        print(json.dumps(summary, indent=2))
    else:
        print(
            f"{summary['collected']} collected, {summary['skipped_existing']} already there, "
            f"{len(failed)} failed, under {out}"
        )
        if partners:
            with_partners = sum(1 for r in results if r.partners)
            print(
                f"{summary['partners']} layout partners (same scene, another variation) for {with_partners} of "
                f"{len(results)} layouts"
            )
        for row in summary["failed"]:
            typer.secho(f"  {row['task']} #{row['index']}: {row['error']}", fg=typer.colors.RED, err=True)
    if failed:
        raise typer.Exit(1)
