"""Training samples from demo folders: (observation history, instruction) -> next keyframe action.

As in PerAct, the input of a sample is the observation at a keyframe (or at the start), the
target the gripper pose at the next keyframe; with demo augmentation, rendered steps between
two keyframes are inputs too. The top level sees the observations at the keyframes the agent
has passed, one per keyframe step; the observations sampled within the current snippet (the
steps since the last keyframe, up to the input) are the ones whose codes vote.
Sampling is task-balanced: a task, then one of its transitions, uniformly; optionally a fixed
fraction of the samples is drawn from the decision transitions only (inputs at the start or at
a keyframe: what the agent acts from in closed loop), which demo augmentation's in-between
inputs otherwise outnumber (meat_off_grill: 7 of 17, the first one 1 of 17). Demos recorded
with `collect --partners` (the same layout under another variation) are sampled as any other.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from model.colors import ColorSwap
from model.inputs import image_stack, resize_stacks
from sim.cameras import CAMERA_NAMES
from sim.demo import Demo, list_episodes, load_demo


@dataclass(frozen=True)
class Transition:
    demo: int
    step: int  # the input step (rendered)
    target: int  # the keyframe step whose gripper pose is the target
    timestep: int  # keyframe actions taken before the input
    # the input is the observation the agent acts from in closed loop (the start or a keyframe),
    # not one of demo augmentation's in-between steps
    decision: bool = True


def transitions(demo: Demo, index: int, demo_augmentation: bool = True) -> list[Transition]:
    """The demo's (input step, target keyframe) pairs: every rendered step of each snippet (demo
    augmentation), or only the snippets' first steps."""
    keyframes = demo.keyframes
    rendered = demo.frame_steps
    out = []
    previous = 0
    for timestep, target in enumerate(keyframes):
        inputs = [s for s in rendered if previous <= s < target] if demo_augmentation else [previous]
        out.extend(Transition(index, step, target, timestep, step == previous) for step in inputs)
        previous = target
    return out


class DemoDataset:
    """All demos of the given tasks under `root`, held in memory."""

    def __init__(
        self,
        root: str | Path,
        tasks: list[str] | None = None,
        demos_per_task: int | None = None,
        demo_augmentation: bool = True,
    ):
        self.root = Path(root)
        paths: list[Path] = []
        for task in tasks or sorted(
            p.name for p in self.root.iterdir() if p.is_dir() and not p.name.startswith(".")
        ):
            found = list_episodes(self.root, task)[:demos_per_task]
            if not found:
                raise FileNotFoundError(f"no demos of task {task!r} under {self.root}")
            paths.extend(found)
        if not paths:
            raise FileNotFoundError(
                f"no demos under {self.root}: record some with `experact collect --out {self.root}`"
            )
        self.demos = [load_demo(path) for path in paths]
        self.tasks = sorted({d.task for d in self.demos})
        self.transitions = [t for i, d in enumerate(self.demos) for t in transitions(d, i, demo_augmentation)]
        self._skill_images: dict[tuple[int, int, int], torch.Tensor] = {}
        self._by_task = {
            task: [i for i, t in enumerate(self.transitions) if self.demos[t.demo].task == task]
            for task in self.tasks
        }
        self._decisions_by_task = {
            task: [i for i in found if self.transitions[i].decision] for task, found in self._by_task.items()
        }

    def all_instructions(self) -> list[str]:
        """Every phrasing of every demo's variation, once each."""
        return list(dict.fromkeys(text for demo in self.demos for text in demo.meta["instructions"]))

    def require_image_size(self, config) -> None:
        """Raise unless every demo was rendered at the image size `config` (a Config) takes."""
        sizes = {d.meta["image_size"] for d in self.demos}
        if sizes != {config.model.image_size}:
            raise ValueError(
                f"the demos under {self.root} have images of size {sorted(sizes)}, the config "
                f"{config.name!r} expects {config.model.image_size}: collect with --image-size "
                f"{config.model.image_size}"
            )

    def __len__(self) -> int:
        return len(self.transitions)

    def sample_indices(
        self, rng: np.random.Generator, batch_size: int, decision_fraction: float = 0.0
    ) -> list[int]:
        """Task-balanced: each sample draws a task uniformly, then one of its transitions (with
        probability `decision_fraction`, one of its decision transitions)."""
        tasks = rng.choice(len(self.tasks), size=batch_size)
        return [self._draw(self.tasks[t], rng, decision_fraction) for t in tasks]

    def _draw(self, task: str, rng: np.random.Generator, decision_fraction: float) -> int:
        """One of the task's transitions, with probability `decision_fraction` one of its decisions."""
        # no extra draw when the fraction is 0, so runs from before the option sample as they did
        if decision_fraction > 0 and self._decisions_by_task[task] and rng.random() < decision_fraction:
            return int(rng.choice(self._decisions_by_task[task]))
        return int(rng.choice(self._by_task[task]))

    def instruction(self, transition: Transition, rng: np.random.Generator, multi_language: bool) -> str:
        phrasings = self.demos[transition.demo].meta["instructions"]
        return phrasings[int(rng.integers(len(phrasings)))] if multi_language else phrasings[0]

    def history_steps(self, transition: Transition, max_history: int) -> list[int]:
        """Observations the top level sees: the start and each keyframe passed, the input standing
        in for the last of them (with demo augmentation it may lie later in that snippet)."""
        decisions = self.decision_steps(transition.demo)[: transition.timestep + 1]
        return (decisions[:-1] + [transition.step])[-max_history:]

    def decision_steps(self, demo_index: int) -> list[int]:
        """The steps each keyframe's action is decided from: the start, then every keyframe but the last."""
        keyframes = self.demos[demo_index].keyframes
        return ([0] + keyframes)[: len(keyframes)]

    def snippet_steps(self, transition: Transition, count: int, rng: np.random.Generator) -> list[int]:
        """Up to `count` rendered steps within the current snippet, ending with the input."""
        demo = self.demos[transition.demo]
        start = ([0] + demo.keyframes)[transition.timestep]
        earlier = [s for s in demo.frame_steps if start <= s < transition.step]
        picked = (
            sorted(rng.choice(earlier, size=min(count - 1, len(earlier)), replace=False).tolist())
            if earlier
            else []
        )
        return picked + [transition.step]

    def cameras(self, demo_index: int, step: int, swap: ColorSwap | None = None) -> dict[str, np.ndarray]:
        """rgb (4, H, W, 3) uint8, depth (4, H, W), intrinsics (4, 3, 3), extrinsics (4, 4, 4);
        with `swap`, the rgb repainted under it (demos without palette images stay as they are)."""
        demo = self.demos[demo_index]
        frame = demo.frame_steps.index(step)
        arrays = {
            kind: np.stack([demo.frames[f"{name}_{kind}"][frame] for name in CAMERA_NAMES])
            for kind in ("rgb", "depth", "intrinsics", "extrinsics")
        }
        if swap is not None and "palette" in demo.meta:
            arrays["rgb"] = swap.repaint(arrays["rgb"], self.palette(demo_index, step))
        return arrays

    def palette(self, demo_index: int, step: int) -> np.ndarray | None:
        """The four cameras' palette images (4, H, W) at a rendered step (1 + the index in
        `meta["palette"]["names"]` of the colour painted at each pixel, 0 for none), or None for a
        demo recorded without them."""
        demo = self.demos[demo_index]
        if "palette" not in demo.meta:
            return None
        frame = demo.frame_steps.index(step)
        return np.stack([demo.frames[f"{name}_palette"][frame] for name in CAMERA_NAMES])

    def skill_image(
        self,
        demo_index: int,
        step: int,
        size: int,
        swap: ColorSwap | None = None,
        cameras: dict[str, np.ndarray] | None = None,
    ) -> torch.Tensor:
        """The top level's view of one rendered step, (16, size, size): built once, then reused
        (each is read ~10 times a run, and resizing is a tenth of a CPU training step); a
        colour-swapped view is built each time, from `cameras` where the caller has already
        repainted this step (`cameras(demo_index, step, swap)`)."""
        if swap is not None:
            seen = cameras if cameras is not None else self.cameras(demo_index, step, swap)
            return resize_stacks(image_stack(seen)[None], size)[0]
        key = (demo_index, step, size)
        if key not in self._skill_images:
            self._skill_images[key] = resize_stacks(image_stack(self.cameras(demo_index, step))[None], size)[
                0
            ]
        return self._skill_images[key]
