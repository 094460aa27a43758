"""The eight tasks of the Ex-PerAct paper, by name (RLBench's, as the paper uses them; docs/architecture.md)."""

from __future__ import annotations

import importlib

from sim.tasks.base import PHASES, Task, Waypoint

TASK_NAMES = (
    "open_drawer",
    "meat_off_grill",
    "slide_block_to_color_target",
    "turn_tap",
    "close_jar",
    "stack_blocks",
    "light_bulb_in",
    "push_buttons",
)

# Probe tasks, not among the eight (nor in "all"): one keyframe each, for `experact bench grounding`.
PROBE_TASKS = ("reach_named_block", "reach_behind_block")
_MODULES = {**{name: name for name in TASK_NAMES}, **{name: "grounding" for name in PROBE_TASKS}}
_CLASS_NAMES = {name: "".join(part.capitalize() for part in name.split("_")) for name in _MODULES}


class UnknownTaskError(ValueError):
    pass


def get_task(name: str) -> type[Task]:
    if name not in _MODULES:
        raise UnknownTaskError(f"unknown task {name!r}; known tasks: {', '.join(TASK_NAMES)}")
    module = importlib.import_module(f"sim.tasks.{_MODULES[name]}")
    return getattr(module, _CLASS_NAMES[name])


def parse_tasks(spec: str) -> list[str]:
    """'all' or a comma-separated list of task names, checked."""
    if spec.strip() == "all":
        return list(TASK_NAMES)
    names = [part.strip() for part in spec.split(",") if part.strip()]
    if not names:
        raise UnknownTaskError("no task named; give 'all' or a comma-separated list")
    for name in names:
        get_task(name)
    return names


__all__ = ["TASK_NAMES", "PHASES", "Task", "Waypoint", "get_task", "parse_tasks", "UnknownTaskError"]
