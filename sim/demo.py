"""Scripted-expert demonstrations: record one, write it atomically, load and verify it.

On disk an episode is a folder `ROOT/TASK/seed_NNNNNN/` holding
- `episode.json`: task, variation, seed, every instruction phrasing, keyframe indices, the
  expert's waypoints (action + phase), and the low-dimensional state of every step
  (robot joints, gripper, every task body's pose and joints: enough to re-render any step);
- `frames.npz`: the four cameras (rgb uint8, depth float32 metres, intrinsics, extrinsics)
  for the keyframes, the first step and every k-th step; for tasks whose instructions name
  colours, also `CAMERA_palette` (uint8): per pixel, 1 + the index in `meta["palette"]` of the
  nameable colour painted there, 0 elsewhere (so training can swap colours, model/colors.py).
The folder is written under a temporary name and renamed when complete, and `episode.json`
records the SHA-256 of `frames.npz`, so a partial or damaged episode fails on load.
"""

from __future__ import annotations

import json
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sim.actions import Action
from sim.cameras import CAMERA_NAMES, CameraFrame, split_segmentation
from sim.env import TaskEnv
from sim.files import atomic_folder, file_sha256
from sim.keyframes import discover_keyframes
from sim.observation import Observation

FORMAT = "experact-demo/1"
EPISODE_FILE = "episode.json"
FRAMES_FILE = "frames.npz"


class DemoError(RuntimeError):
    """A demo on disk is missing, partial or damaged."""


class ExpertFailedError(RuntimeError):
    """The scripted expert did not solve this seed; the episode is not saved."""


@dataclass
class Demo:
    meta: dict
    frames: dict[str, np.ndarray] = field(default_factory=dict)  # name -> (F, ...) arrays

    @property
    def task(self) -> str:
        return self.meta["task"]

    @property
    def steps(self) -> list[dict]:
        return self.meta["steps"]

    @property
    def keyframes(self) -> list[int]:
        return self.meta["keyframes"]

    @property
    def frame_steps(self) -> list[int]:
        return self.meta["frames"]["steps"]

    def observation(self, step: int) -> Observation:
        """The recorded observation at `step` (one of `frame_steps`)."""
        if step not in self.frame_steps:
            raise KeyError(f"step {step} was not rendered; rendered steps: {self.frame_steps}")
        index = self.frame_steps.index(step)
        state = self.steps[step]
        cameras = {
            name: CameraFrame(
                rgb=self.frames[f"{name}_rgb"][index],
                depth=self.frames[f"{name}_depth"][index],
                intrinsics=self.frames[f"{name}_intrinsics"][index],
                extrinsics=self.frames[f"{name}_extrinsics"][index],
            )
            for name in self.meta["cameras"]
        }
        return Observation(
            cameras=cameras,
            gripper_pose=np.asarray(state["gripper_pose"]),
            gripper_open=state["gripper_open"],
            finger_positions=np.asarray(state["finger_positions"]),
            timestep=sum(k <= step for k in self.keyframes),  # keyframe actions taken so far
        )

    def keyframe_action(self, step: int) -> Action:
        """PerAct's target for a keyframe: the gripper pose and state reached there."""
        state = self.steps[step]
        pose = state["gripper_pose"]
        return Action.make(pose[:3], pose[3:], state["gripper_open"] > 0.5, state["ignore_collisions"])


def record_demo(
    task: str,
    seed: int,
    variation: int | None = None,
    image_size: int = 128,
    frame_every: int = 10,
    env: TaskEnv | None = None,
    layout_variation: int | None = None,
) -> Demo:
    """Run the scripted expert on (task, seed) and return the demo; raise if it fails.
    `layout_variation`: in that variation's scene (a layout partner, `TaskEnv.reset`)."""
    own_env = env is None
    env = env or TaskEnv(task, image_size=image_size)
    try:
        env.reset(seed, variation, render=False, layout_variation=layout_variation)
        scene = env.scene
        steps: list[dict] = []
        current = {"phase": "approach", "ignore_collisions": False}

        def record() -> None:
            steps.append({**scene.low_dim_state(), **current})

        record()
        scene.recorder = record
        waypoints = []
        for waypoint in env.expert():
            current = {"phase": waypoint.phase, "ignore_collisions": waypoint.action.ignore_collisions}
            result = env.step(waypoint.action, render=False)
            if result.failure is not None:
                raise ExpertFailedError(
                    f"{task} seed {seed}: expert {waypoint.phase} waypoint failed ({result.failure.value})"
                )
            motion = scene.motions[-1]
            waypoints.append(
                {
                    "step": len(steps) - 1,
                    "phase": waypoint.phase,
                    "action": waypoint.action.to_dict(),
                    "planned": motion.planned,
                    "plan_ms": motion.plan_ms,
                    **({"path": [list(q) for q in motion.path]} if motion.planned else {}),
                }
            )
        scene.recorder = None  # the last step is the end of the last waypoint, as in RLBench's keyframes
        scene.settle(env.task.settle_seconds)
        success = env.success()
        if not success:
            raise ExpertFailedError(f"{task} seed {seed}: the expert ran but the success check is false")

        keyframes = discover_keyframes(
            [s["gripper_open"] for s in steps], [s["joint_velocities"] for s in steps]
        )
        frame_steps = sorted({0, *keyframes, *range(0, len(steps), max(1, frame_every))})
        colors = env.task_cls.colors
        frames = _render_steps(env, steps, frame_steps, colors)
        meta = {
            "format": FORMAT,
            "task": task,
            "variation": env.variation,
            "layout_variation": env.layout_variation,  # whose scene: the variation's own unless a partner
            "seed": int(seed),
            "instructions": env.instructions,
            "image_size": image_size,
            "cameras": list(CAMERA_NAMES),
            "frame_every": frame_every,
            "success": success,
            "keyframes": keyframes,
            "waypoints": waypoints,
            "steps": steps,
            "frames": {"file": FRAMES_FILE, "steps": frame_steps},
        }
        if colors:
            meta["palette"] = {
                "names": list(colors),
                "rgb": [list(map(float, rgb)) for rgb in colors.values()],
            }
        return Demo(meta=meta, frames=frames)
    finally:
        if own_env:
            env.close()


def _render_steps(
    env: TaskEnv, steps: list[dict], frame_steps: list[int], colors: dict[str, tuple] | None = None
) -> dict[str, np.ndarray]:
    """Re-render recorded steps by restoring each step's poses (the episode is over by now);
    with `colors`, also where each of them is painted (`CAMERA_palette`)."""
    out: dict[str, list] = {}
    for step in frame_steps:
        env.scene.restore_visual_state(steps[step])
        painted = _painted_links(env.scene, colors) if colors else None
        for name, frame in env.scene.render(CAMERA_NAMES, segmentation=bool(colors)).items():
            if painted is not None:
                out.setdefault(f"{name}_palette", []).append(_palette_image(frame.segmentation, painted))
            out.setdefault(f"{name}_rgb", []).append(frame.rgb)
            out.setdefault(f"{name}_depth", []).append(frame.depth)
            out.setdefault(f"{name}_intrinsics", []).append(frame.intrinsics.astype(np.float32))
            out.setdefault(f"{name}_extrinsics", []).append(frame.extrinsics.astype(np.float32))
    return {key: np.stack(values) for key, values in out.items()}


def _painted_links(scene, colors: dict[str, tuple]) -> dict[tuple[int, int], int]:
    """(body, link) -> 1 + index in `colors` of the task bodies' links painted in one of them now
    (a pressed button's or a lit bulb's new paint is not one: it is looked up at every step)."""
    wanted = {tuple(np.round(rgb, 6)): k + 1 for k, rgb in enumerate(colors.values())}
    return {
        link: wanted[key]
        for link, rgba in scene.link_colors().items()
        if (key := tuple(np.round(rgba[:3], 6))) in wanted and rgba[3] > 0
    }


def _palette_image(segmentation: np.ndarray, painted: dict[tuple[int, int], int]) -> np.ndarray:
    body, link = split_segmentation(segmentation)
    index = np.zeros(segmentation.shape, dtype=np.uint8)
    for (painted_body, painted_link), k in painted.items():
        index[(body == painted_body) & (link == painted_link)] = k
    return index


def episode_dir(root: str | os.PathLike, task: str, seed: int, partner_variation: int | None = None) -> Path:
    """`TASK/seed_NNNNNN`; a layout partner (the same seed's scene with another variation) adds `_vK`."""
    suffix = "" if partner_variation is None else f"_v{int(partner_variation)}"
    return Path(root) / task / f"seed_{int(seed):06d}{suffix}"


def save_demo(demo: Demo, root: str | os.PathLike) -> Path:
    """Write the episode folder atomically: a temporary sibling folder, then one rename."""
    partner = demo.meta["variation"] if demo.meta.get("partner_of") is not None else None
    final = episode_dir(root, demo.task, demo.meta["seed"], partner)
    with atomic_folder(final) as tmp:
        frames_path = tmp / FRAMES_FILE
        with open(frames_path, "wb") as handle:
            np.savez_compressed(handle, **demo.frames)
            handle.flush()
            os.fsync(handle.fileno())
        meta = {**demo.meta, "frames": {**demo.meta["frames"], "sha256": file_sha256(frames_path)}}
        with open(tmp / EPISODE_FILE, "w") as handle:
            json.dump(meta, handle)
            handle.flush()
            os.fsync(handle.fileno())
    return final


def read_meta(path: str | os.PathLike) -> dict:
    """The episode's JSON, checked for format and completeness (frames not loaded)."""
    path = Path(path)
    meta_path = path / EPISODE_FILE
    if not meta_path.is_file():
        raise DemoError(f"{meta_path}: missing (not an episode folder, or an unfinished write)")
    try:
        meta = json.loads(meta_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DemoError(f"{meta_path}: not valid JSON ({exc})") from exc
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise DemoError(f"{meta_path}: not an {FORMAT} episode")
    required = ("task", "variation", "seed", "instructions", "keyframes", "steps", "frames")
    missing = [key for key in required if key not in meta]
    if missing:
        raise DemoError(f"{meta_path}: missing fields {missing}")
    return meta


def load_demo(path: str | os.PathLike, frames: bool = True) -> Demo:
    path = Path(path)
    meta = read_meta(path)
    if not frames:
        return Demo(meta=meta)
    frames_path = path / FRAMES_FILE
    if not frames_path.is_file():
        raise DemoError(f"{frames_path}: missing")
    if file_sha256(frames_path) != meta["frames"].get("sha256"):
        raise DemoError(f"{frames_path}: checksum mismatch (truncated or modified)")
    try:
        with np.load(frames_path) as archive:
            arrays = {key: archive[key] for key in archive.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as exc:
        raise DemoError(f"{frames_path}: cannot be read ({exc})") from exc
    count = len(meta["frames"]["steps"])
    kinds = ("rgb", "depth", "intrinsics", "extrinsics") + (("palette",) if "palette" in meta else ())
    for name in meta["cameras"]:
        for kind in kinds:
            key = f"{name}_{kind}"
            if key not in arrays or len(arrays[key]) != count:
                raise DemoError(f"{frames_path}: array {key} missing or of the wrong length")
    return Demo(meta=meta, frames=arrays)


def is_complete(path: str | os.PathLike) -> bool:
    """The folder holds a whole episode: its JSON reads and its frames match their recorded
    checksum (a truncated or altered demo is not complete, so `collect` records it again)."""
    try:
        meta = read_meta(path)
        frames = Path(path) / FRAMES_FILE
        return frames.is_file() and file_sha256(frames) == meta["frames"].get("sha256")
    except DemoError:
        return False


def list_episodes(root: str | os.PathLike, task: str | None = None) -> list[Path]:
    """Complete-looking episode folders under `root` (temporary folders are skipped)."""
    root = Path(root)
    pattern = f"{task}/seed_*" if task else "*/seed_*"
    return sorted(p for p in root.glob(pattern) if p.is_dir() and not p.name.startswith("."))
