"""PerAct's keyframe heuristic: gripper changes, the last step, and places where the arm stops."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def _is_stopped(gripper_open: Sequence[float], still: bool, i: int, stopped_buffer: int) -> bool:
    """`still`: every joint velocity at step i within the stopping delta."""
    n = len(gripper_open)
    second_to_last = i == n - 2
    gripper_unchanged = (
        2 <= i < n - 2
        and gripper_open[i] == gripper_open[i + 1]
        and gripper_open[i] == gripper_open[i - 1]
        and gripper_open[i - 2] == gripper_open[i - 1]
    )
    return stopped_buffer <= 0 and still and not second_to_last and gripper_unchanged


def discover_keyframes(
    gripper_open: Sequence[float], joint_velocities, stopping_delta: float = 0.1
) -> list[int]:
    """Step indices of keyframes: the gripper changed, it is the last step, or the arm stopped
    (all joint velocities within `stopping_delta` with the gripper unchanged over i-2..i+1,
    not the second-to-last step, at least 4 steps after the previous stop, and the arm moved
    since the previous keyframe: a pause that began at a gripper change is that keyframe)."""
    velocities = np.asarray(joint_velocities, dtype=float)
    keyframes: list[int] = []
    previous_open = gripper_open[0]
    stopped_buffer = 0
    moved = False  # since the previous keyframe
    for i in range(len(gripper_open)):
        still = bool(np.allclose(velocities[i], 0.0, atol=stopping_delta))
        stopped = moved and _is_stopped(gripper_open, still, i, stopped_buffer)
        stopped_buffer = 4 if stopped else stopped_buffer - 1
        moved = moved or not still
        last = i == len(gripper_open) - 1
        if i != 0 and (gripper_open[i] != previous_open or last or stopped):
            keyframes.append(i)
            moved = False
        previous_open = gripper_open[i]
    if len(keyframes) > 1 and keyframes[-1] - 1 == keyframes[-2]:
        keyframes.pop(-2)
    return keyframes
