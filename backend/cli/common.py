"""What every command shares: one-line errors and the cheap checks made before any slow import."""

from __future__ import annotations

from pathlib import Path

import typer

JSON_HELP = "Print a machine-readable JSON result instead of the human-readable one."


def fail(message: str, code: int = 2) -> None:
    typer.secho(f"error: {message}", fg=typer.colors.RED, err=True)
    raise typer.Exit(code)


def checkpoint_or_fail(path: Path, flag: str | None = None) -> None:
    """Refuse a checkpoint path that is not a file, before any slow import."""
    if not path.is_file():
        inside = path / "checkpoint.pt"
        hint = f" (a folder: did you mean {inside}?)" if inside.is_file() else ""
        fail(f"{flag + ' ' if flag else ''}{path}: no such checkpoint{hint}")


def decoding_or_fail(base: dict | None = None, **flags):
    """The checkpoint's decoding (`base`, a Decoding's dict; PerAct's when None) with the decoding
    flags that were given (readout, grasp_axis, no_op_radius; None: not given), or a one-line error."""
    from model.decoding import Decoding

    try:  # typer's min= lets inf through
        return Decoding.from_dict(base).replace(**flags)
    except ValueError as exc:
        fail(
            str(exc)
            .replace("grasp_axis", "--grasp-axis")
            .replace("no_op_radius", "--no-op-radius")
            .replace("unknown readout", "unknown --readout")
        )


def tasks_or_fail(spec: str) -> list[str]:
    from sim.tasks import UnknownTaskError, parse_tasks

    try:
        return parse_tasks(spec)
    except UnknownTaskError as exc:
        fail(str(exc))
