"""Training batches: sampled transitions -> the network's input (`Batch`) and the targets.

`make_batch` is what training and `evaluate` both read demos through: the current point clouds,
the top level's history (or its snippet alone), the skill repulsion's negatives, the words, and the
targets, with PerAct's SE(3) augmentation and colour swaps when asked.
"""

from __future__ import annotations

import numpy as np
import torch

from model.colors import draw_swap
from model.config import Config
from model.dataset import DemoDataset
from model.inputs import (
    IMAGE_CHANNELS,
    MAX_HISTORY,
    PROPRIO_DIM,
    history_tensors,
    pad,
    point_cloud,
    proprio_vector,
)
from model.named import NAMED_WORDS, named_pixels, named_voxel_targets
from model.network import Batch
from model.targets import augment_se3, hover_target, quaternion_to_bins
from model.text import TextEncoder

NEGATIVES = 4  # other decision observations drawn per sample for skill_repulsion


def make_batch(
    dataset: DemoDataset,
    indices: list[int],
    rng: np.random.Generator,
    config: Config,
    encoder: TextEncoder,
    augment: bool,
) -> tuple[Batch, dict]:
    """The network's input for the sampled transitions (the current point clouds, the top level's
    history, the words) and the targets: "position" (B, 3) metres, "rotation" (B, 3) Euler bins,
    "gripper" and "collision" classes (B,), with hover heights "hover" (B,)."""
    cfg, tcfg = config.model, config.train
    points, colors, positions, quaternions, gripper, collide, proprio, texts = [], [], [], [], [], [], [], []
    hovers, named, named_known = [], [], []
    histories, negatives = [], []
    swapped = False
    for index in indices:
        transition = dataset.transitions[index]
        demo = dataset.demos[transition.demo]
        text = dataset.instruction(transition, rng, tcfg.multi_language)
        swap = None  # no draw without the option, so earlier runs sample as they did
        if augment and tcfg.color_swap > 0 and "palette" in demo.meta and rng.random() < tcfg.color_swap:
            swap = draw_swap(demo.meta["palette"], rng)
            text, swapped = swap.instruction(text), True
        texts.append(text)
        seen = dataset.cameras(transition.demo, transition.step, swap)
        cloud, color = point_cloud(seen)
        points.append(cloud)
        colors.append(color)
        if cfg.named_voxels:  # which points show a colour the words name (model/named.py)
            palette = dataset.palette(transition.demo, transition.step)
            named_known.append(palette is not None)
            named.append(
                torch.zeros(len(cloud), NAMED_WORDS)
                if palette is None
                else torch.from_numpy(
                    named_pixels(
                        palette, demo.meta["palette"]["names"], text, swap.mapping if swap else None
                    ).reshape(-1, NAMED_WORDS)
                )
            )
        action = demo.keyframe_action(transition.target)
        position = action.position
        if cfg.hover_heights:  # a hover keyframe: the heatmap learns the keyframe below it
            following = demo.keyframes[transition.timestep + 1 : transition.timestep + 2]
            below = demo.keyframe_action(following[0]).position if following else None
            position, hover = hover_target(action.position, below, cfg.hover_heights)
            hovers.append(hover)
        positions.append(position)
        quaternions.append(action.quaternion)
        gripper.append(int(action.gripper_open))
        collide.append(int(action.ignore_collisions))
        state = demo.steps[transition.step]
        proprio.append(
            proprio_vector(
                state["gripper_open"], state["finger_positions"], transition.timestep, cfg.max_timestep
            )
        )
        # The top level: earlier decisions, then observations sampled within the current snippet.
        decisions = dataset.history_steps(transition, MAX_HISTORY)[:-1]
        snippet = dataset.snippet_steps(transition, cfg.skill_history, rng)
        if cfg.policy == "image_bc":  # the image baseline sees the current observation only
            decisions, snippet = [], [transition.step]
        if cfg.skill_context == "snippet":  # no clock: positions counted back from the input, time 0
            decisions = []
            times, clocks = list(range(len(snippet)))[::-1], [0] * len(snippet)
        else:
            times = list(range(len(decisions))) + [transition.timestep] * len(snippet)
            clocks = times
        steps = decisions + snippet
        # a swapped current view is repainted once, for the voxels and the top level alike
        stacks = [
            dataset.skill_image(
                transition.demo, s, cfg.skill_image_size, swap, seen if s == transition.step else None
            )
            for s in steps
        ]
        proprios = [top_level_proprio(demo, s, t, cfg) for s, t in zip(steps, clocks)]
        histories.append((*history_tensors(stacks, proprios, times, cfg.skill_image_size), len(decisions)))
        if cfg.skill_repulsion:
            others = [
                s for j, s in enumerate(dataset.decision_steps(transition.demo)) if j != transition.timestep
            ]
            drawn = (
                sorted(rng.choice(others, size=min(NEGATIVES, len(others)), replace=False).tolist())
                if others
                else []
            )
            negatives.append(
                (
                    [dataset.skill_image(transition.demo, s, cfg.skill_image_size, swap) for s in drawn],
                    [top_level_proprio(demo, s, 0, cfg) for s in drawn],
                )
            )

    points_t = torch.stack(points)
    positions_np, quaternions_np = np.asarray(positions), np.asarray(quaternions)
    if augment:
        points_t, positions_np, quaternions_np = augment_se3(
            points_t,
            positions_np,
            quaternions_np,
            cfg.bounds,
            rng,
            tcfg.augment_translation,
            tcfg.augment_yaw_degrees,
            360 / cfg.rotation_bins,
        )
    lang_tokens, lang_mask = encoder.encode(
        texts, cache=not swapped
    )  # swapped phrasings are too many to keep

    length = max(len(h[0]) for h in histories)
    history_mask = pad([torch.ones(len(h[0]), dtype=torch.bool) for h in histories], length)
    vote_mask = pad([torch.arange(len(h[0])) >= h[3] for h in histories], length)
    batch = Batch(
        points=points_t,
        colors=torch.stack(colors),
        proprio=torch.stack(proprio),
        lang_tokens=lang_tokens,
        lang_mask=lang_mask,
        history_images=pad([h[0] for h in histories], length),
        history_proprio=pad([h[1] for h in histories], length),
        history_timesteps=pad([h[2] for h in histories], length),
        history_mask=history_mask,
        vote_mask=vote_mask & history_mask,
        **(negative_tensors(negatives, cfg.skill_image_size) if negatives else {}),
    )
    targets = {
        "position": torch.as_tensor(positions_np, dtype=torch.float32),
        "rotation": torch.as_tensor(
            np.stack([quaternion_to_bins(q, cfg.rotation_bins) for q in quaternions_np])
        ),
        "gripper": torch.tensor(gripper),
        "collision": torch.tensor(collide),
    }
    if cfg.hover_heights:
        targets["hover"] = torch.tensor(hovers)
    if cfg.named_voxels:  # on the augmented points: the labels move with them
        targets["named"] = named_voxel_targets(points_t, torch.stack(named), cfg.bounds, cfg.c2f_voxels)
        targets["named_known"] = torch.tensor(named_known)
    return batch, targets


def top_level_proprio(demo, step: int, clock: int, cfg) -> torch.Tensor:
    """The top level's proprioception at a demo step, its time entry read from `clock`."""
    state = demo.steps[step]
    return proprio_vector(state["gripper_open"], state["finger_positions"], clock, cfg.max_timestep)


def negative_tensors(negatives: list[tuple[list, list]], image_size: int) -> dict[str, torch.Tensor]:
    """Each sample's (image stacks, proprio vectors) of negatives -> Batch's negative_* fields, padded."""
    count = max(len(images) for images, _ in negatives)
    shape = (IMAGE_CHANNELS, image_size, image_size)
    images = [torch.stack(i) if i else torch.zeros(0, *shape) for i, _ in negatives]
    proprios = [torch.stack(p) if p else torch.zeros(0, PROPRIO_DIM) for _, p in negatives]
    return {
        "negative_images": pad(images, count),
        "negative_proprio": pad(proprios, count),
        "negative_mask": pad([torch.ones(len(i), dtype=torch.bool) for i, _ in negatives], count),
    }
