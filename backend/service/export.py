"""An episode of the skill log as one file a researcher takes away: JSON (everything, the frames as
base64 PNG) or HDF5 (arrays a training script reads directly).

The HDF5 layout, per episode (one file), after the robomimic / ACT convention:

    /                      attrs: episode (JSON: task, variation, seed, instruction, agent, success, ...)
    /observations/images/CAMERA   (T + 1, H, W, 3) uint8: the RGB the agent saw before each step,
                                  and after the last (frame t = steps: the final observation)
    /action/position       (T, 3) float32 metres
    /action/quaternion     (T, 4) float32 x, y, z, w
    /action/gripper_open   (T,) bool
    /action/ignore_collisions (T,) bool
    /skill/code            (T,) int32, -1 where the model has no skill level
    /skill/forced          (T,) bool: an intervention, not the agent's own code
    /step/t                (T,) int32
    /step/trace            (T,) JSON strings (the agent's full trace: distances, top cells, ...)
    /step/phase, /step/nearest  (T,) strings ("" where unknown)

A camera without a frame at some t (an episode cut short) is left out of the images rather than
padded with invented pixels.
"""

from __future__ import annotations

import base64
import io
import json

import numpy as np
from PIL import Image

from sim.cameras import CAMERA_NAMES

FORMAT = "experact-episode/1"


def episode_frames(store, episode_id: int, steps: int) -> dict[int, dict[str, bytes]]:
    """{t: {camera: PNG bytes}} for t = 0..steps, as the log holds them."""
    frames: dict[int, dict[str, bytes]] = {}
    for t in range(steps + 1):
        for camera in CAMERA_NAMES:
            png = store.get_frame(episode_id, t, camera)
            if png is not None:
                frames.setdefault(t, {})[camera] = png
    return frames


def to_json(episode: dict, steps: list[dict], frames: dict[int, dict[str, bytes]]) -> dict:
    """Everything the log holds of the episode; frames as base64 PNG by step and camera."""
    return {
        "format": FORMAT,
        "episode": episode,
        "steps": steps,
        "frames": {
            str(t): {camera: base64.b64encode(png).decode() for camera, png in by_camera.items()}
            for t, by_camera in sorted(frames.items())
        },
    }


def to_hdf5(episode: dict, steps: list[dict], frames: dict[int, dict[str, bytes]]) -> bytes:
    """The HDF5 file (module docstring) in memory."""
    import h5py

    buffer = io.BytesIO()
    with h5py.File(buffer, "w") as f:
        f.attrs["format"] = FORMAT
        f.attrs["episode"] = json.dumps(episode)
        images = f.create_group("observations/images")
        for camera in CAMERA_NAMES:
            ts = [t for t in sorted(frames) if camera in frames[t]]
            if ts and ts == list(range(len(ts))):  # a full run of frames from t = 0
                stack = np.stack(
                    [np.asarray(Image.open(io.BytesIO(frames[t][camera])).convert("RGB")) for t in ts]
                )
                images.create_dataset(camera, data=stack, compression="gzip", compression_opts=4)
        actions = [step["action"] for step in steps]
        group = f.create_group("action")
        group["position"] = np.asarray([a["position"] for a in actions], dtype=np.float32).reshape(-1, 3)
        group["quaternion"] = np.asarray([a["quaternion"] for a in actions], dtype=np.float32).reshape(-1, 4)
        group["gripper_open"] = np.asarray([bool(a["gripper_open"]) for a in actions], dtype=bool)
        group["ignore_collisions"] = np.asarray([bool(a["ignore_collisions"]) for a in actions], dtype=bool)
        skill = f.create_group("skill")
        skill["code"] = np.asarray(
            [-1 if s["skill_code"] is None else s["skill_code"] for s in steps], dtype=np.int32
        )
        skill["forced"] = np.asarray([bool(s["forced"]) for s in steps], dtype=bool)
        strings = h5py.string_dtype()
        step = f.create_group("step")
        step["t"] = np.asarray([s["t"] for s in steps], dtype=np.int32)
        step.create_dataset("trace", data=[json.dumps(s.get("trace") or {}) for s in steps], dtype=strings)
        step.create_dataset("phase", data=[s.get("phase") or "" for s in steps], dtype=strings)
        step.create_dataset("nearest", data=[s.get("nearest") or "" for s in steps], dtype=strings)
    return buffer.getvalue()
