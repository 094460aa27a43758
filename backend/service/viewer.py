"""The Viser 3D viewer: one episode's steps, scrubbed with a slider.

A step shows the occupied voxels (one batched mesh of boxes, coloured by their RGB), the
translation heatmap's top voxels (spheres sized by probability), the predicted gripper pose
(a coordinate frame plus a two-finger glyph, open or closed) and, when known, the expert's
pose in another colour. `StepScene` is the plain-array record of one step, so the app can
store it or send it between processes without pickle.
"""

from __future__ import annotations

import io
import threading
from dataclasses import MISSING, dataclass, fields

import numpy as np
import trimesh
import viser

FORMAT_VERSION = 1

PREDICTED_COLOR = (255, 140, 0)  # orange
EXPERT_COLOR = (40, 200, 80)  # green
TOP_HIGH_COLOR = np.array([255, 0, 255], dtype=np.float32)  # magenta: the best voxel
TOP_LOW_COLOR = np.array([255, 230, 0], dtype=np.float32)  # yellow: the K-th

# Panda-like glyph in the gripper frame (metres): fingers along local y, approach along +z,
# fingertips at the TCP (the frame origin), as for panda_grasptarget in sim/robot.py.
FINGER_LENGTH, FINGER_THICKNESS, PALM_WIDTH = 0.045, 0.012, 0.11
FINGER_GAP = {True: 0.04, False: 0.008}  # half the finger spacing, open / closed


@dataclass
class StepScene:
    """What the viewer draws for one step; arrays only, so it round-trips through npz."""

    voxel_centers: np.ndarray  # (N, 3) float32, world metres, occupied voxels only
    voxel_colors: np.ndarray  # (N, 3) uint8
    voxel_edge: float  # voxel edge length, metres
    top_positions: np.ndarray  # (K, 3) float32: the translation heatmap's top voxels
    top_probabilities: np.ndarray  # (K,) float32
    predicted_position: np.ndarray  # (3,)
    predicted_quaternion: np.ndarray  # (4,) x, y, z, w
    predicted_gripper_open: bool
    expert_position: np.ndarray | None = None  # (3,)
    expert_quaternion: np.ndarray | None = None  # (4,) x, y, z, w
    skill_code: int | None = None
    title: str = ""

    def __post_init__(self):
        # Normalise dtypes and check shapes once, so drawing and serialising can trust them.
        self.voxel_centers = _array(self.voxel_centers, np.float32, (-1, 3), "voxel_centers")
        self.voxel_colors = _array(self.voxel_colors, np.uint8, (-1, 3), "voxel_colors")
        if len(self.voxel_colors) != len(self.voxel_centers):
            raise ValueError(f"voxel_colors has {len(self.voxel_colors)} rows, voxel_centers {len(self.voxel_centers)}")
        self.voxel_edge = float(self.voxel_edge)
        if not self.voxel_edge > 0:
            raise ValueError(f"voxel_edge must be positive, got {self.voxel_edge}")
        self.top_positions = _array(self.top_positions, np.float32, (-1, 3), "top_positions")
        self.top_probabilities = _array(self.top_probabilities, np.float32, (-1,), "top_probabilities")
        if len(self.top_probabilities) != len(self.top_positions):
            raise ValueError(f"top_probabilities has {len(self.top_probabilities)} values, "
                             f"top_positions {len(self.top_positions)}")
        self.predicted_position = _array(self.predicted_position, np.float64, (3,), "predicted_position")
        self.predicted_quaternion = _array(self.predicted_quaternion, np.float64, (4,), "predicted_quaternion")
        self.predicted_gripper_open = bool(self.predicted_gripper_open)
        if (self.expert_position is None) != (self.expert_quaternion is None):
            raise ValueError("expert_position and expert_quaternion must be given together")
        if self.expert_position is not None:
            self.expert_position = _array(self.expert_position, np.float64, (3,), "expert_position")
            self.expert_quaternion = _array(self.expert_quaternion, np.float64, (4,), "expert_quaternion")
        self.skill_code = None if self.skill_code is None else int(self.skill_code)
        self.title = str(self.title)

    def to_bytes(self) -> bytes:
        """A compressed npz archive; optional fields that are None are left out."""
        arrays = {"format_version": np.int64(FORMAT_VERSION)}
        for f in fields(self):
            value = getattr(self, f.name)
            if value is not None:
                arrays[f.name] = np.asarray(value)  # a str becomes a '<U' array: no pickle
        buffer = io.BytesIO()
        np.savez_compressed(buffer, **arrays)
        return buffer.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes) -> StepScene:
        try:
            with np.load(io.BytesIO(data), allow_pickle=False) as archive:
                arrays = {key: archive[key] for key in archive.files}
        except Exception as error:  # np.load raises many kinds (BadZipFile, pickle refusal, EOF...)
            raise ValueError(f"not a StepScene archive (expected an npz file): {error}") from error
        version = arrays.pop("format_version", None)
        if version is None or version.shape != () or int(version) != FORMAT_VERSION:
            raise ValueError(f"not a StepScene archive of format {FORMAT_VERSION} (format_version={version})")
        names = {f.name for f in fields(cls)}
        required = {f.name for f in fields(cls) if f.default is MISSING}
        missing, unknown = required - arrays.keys(), arrays.keys() - names
        if missing or unknown:
            raise ValueError(f"bad StepScene archive: missing {sorted(missing)}, unknown {sorted(unknown)}")
        values = {key: (value.item() if value.ndim == 0 else value) for key, value in arrays.items()}
        try:
            return cls(**values)
        except (TypeError, ValueError) as error:
            raise ValueError(f"bad StepScene archive: {error}") from error


def _array(value, dtype, shape: tuple, name: str) -> np.ndarray:
    out = np.asarray(value, dtype=dtype)
    if out.ndim != len(shape) or any(want not in (-1, got) for want, got in zip(shape, out.shape)):
        raise ValueError(f"{name} must have shape {shape} (-1: any), got {out.shape}")
    return out


def scene_from_voxels(voxels, bounds, action, trace, expert=None, title: str = "") -> StepScene:
    """voxels: the Voxelizer output for one observation, (10, D, D, D) (a leading batch of 1
    is allowed), torch tensor or ndarray; bounds: (6,) x0 y0 z0 x1 y1 z1;
    action / expert: sim.actions.Action; trace: model.agent.SkillTrace."""
    if hasattr(voxels, "detach"):  # a torch tensor, without importing torch here
        voxels = voxels.detach().cpu().numpy()
    grid = np.asarray(voxels)
    if grid.ndim == 5 and grid.shape[0] == 1:
        grid = grid[0]
    if grid.ndim != 4 or grid.shape[0] != 10:
        raise ValueError(f"voxels must have shape (10, D, D, D), got {grid.shape}")
    bounds = np.asarray(bounds, dtype=np.float64).reshape(6)
    edge = (bounds[3:] - bounds[:3]) / np.array(grid.shape[1:])  # (3,) per axis
    index = np.argwhere(grid[9] > 0.5)  # (N, 3) occupied cells
    centers = bounds[:3] + (index + 0.5) * edge  # grid-cell centres, so the boxes tile
    rgb = grid[3:6, index[:, 0], index[:, 1], index[:, 2]].T  # (N, 3) in [-1, 1]
    colors = np.clip(np.round((rgb + 1.0) * 127.5), 0, 255)
    top = trace.translation_top
    return StepScene(
        voxel_centers=centers,
        voxel_colors=colors,
        voxel_edge=float(edge.min()),
        top_positions=np.array([entry["position"] for entry in top], dtype=np.float32).reshape(-1, 3),
        top_probabilities=np.array([entry["probability"] for entry in top], dtype=np.float32),
        predicted_position=action.position,
        predicted_quaternion=action.quaternion,
        predicted_gripper_open=action.gripper_open,
        expert_position=None if expert is None else expert.position,
        expert_quaternion=None if expert is None else expert.quaternion,
        skill_code=trace.code,
        title=title,
    )


def _wxyz(quaternion_xyzw: np.ndarray) -> np.ndarray:
    x, y, z, w = quaternion_xyzw
    return np.array([w, x, y, z])


def _gripper_boxes(gripper_open: bool) -> np.ndarray:
    """Centres (3, 3) of the glyph's palm and two fingers in the gripper frame."""
    gap = FINGER_GAP[gripper_open]
    finger_z = -FINGER_LENGTH / 2
    palm_z = -FINGER_LENGTH - FINGER_THICKNESS / 2
    return np.array([[0.0, 0.0, palm_z], [0.0, gap + FINGER_THICKNESS / 2, finger_z],
                     [0.0, -gap - FINGER_THICKNESS / 2, finger_z]])


_GRIPPER_SCALES = np.array([[FINGER_THICKNESS, PALM_WIDTH, FINGER_THICKNESS],  # palm
                            [FINGER_THICKNESS, FINGER_THICKNESS, FINGER_LENGTH],  # fingers
                            [FINGER_THICKNESS, FINGER_THICKNESS, FINGER_LENGTH]])


class _Pose:
    """A gripper pose in the scene: a coordinate frame with a two-finger glyph under it."""

    def __init__(self, server: viser.ViserServer, name: str, color: tuple, box):
        self.frame = server.scene.add_frame(name, axes_length=0.08, axes_radius=0.004, origin_color=color)
        self.glyph = server.scene.add_batched_meshes_simple(
            f"{name}/gripper", box.vertices, box.faces,
            batched_wxyzs=np.tile([1.0, 0.0, 0.0, 0.0], (3, 1)), batched_positions=_gripper_boxes(True),
            batched_scales=_GRIPPER_SCALES, batched_colors=color, lod="off")

    def update(self, position, quaternion_xyzw, gripper_open: bool = True, visible: bool = True) -> None:
        # Property writes send only what changed (viser skips equal values).
        self.frame.visible = visible
        if visible:
            self.frame.position = np.asarray(position, dtype=np.float64)
            self.frame.wxyz = _wxyz(quaternion_xyzw)
            self.glyph.batched_positions = _gripper_boxes(gripper_open)


class Viewer:
    """A Viser server showing one episode; show() replaces it, the slider scrubs its steps."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8080):
        self.host, self.port = host, port
        self._server: viser.ViserServer | None = None
        # Re-entrant: assigning the slider's value from show() runs its on_update callback in
        # the same thread. The callback also runs on viser's thread pool, show() on FastAPI's.
        self._lock = threading.RLock()
        self._scenes: list[StepScene] = []
        self._title = ""
        self._t = 0
        self._box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))  # scaled per instance
        self._sphere = trimesh.creation.icosphere(subdivisions=1, radius=1.0)

    def start(self) -> None:
        with self._lock:
            if self._server is not None:
                return
            server = viser.ViserServer(host=self.host, port=self.port, label="Ex-PerAct viewer", verbose=False)
            server.scene.set_up_direction("+z")  # the simulator's world is z-up
            # No HDRI environment and no shadow pass: voxels keep their true RGB, and a frame
            # without a GPU (software WebGL) costs ~20 ms instead of ~800 ms at 5,000 voxels.
            server.scene.configure_environment_map(None)
            server.scene.configure_default_lights(cast_shadow=False)
            self._info = server.gui.add_markdown("No episode shown yet.")
            self._slider = server.gui.add_slider("step", min=0, max=0, step=1, initial_value=0, disabled=True)
            self._slider.on_update(self._on_slider)
            self._predicted = _Pose(server, "/predicted", PREDICTED_COLOR, self._box)
            self._expert = _Pose(server, "/expert", EXPERT_COLOR, self._box)
            self._predicted.update((0, 0, 0), (0, 0, 0, 1), visible=False)
            self._expert.update((0, 0, 0), (0, 0, 0, 1), visible=False)
            self._server = server

    @property
    def url(self) -> str:
        if self._server is None:
            raise RuntimeError("the viewer is not started")
        host = "127.0.0.1" if self.host in ("", "0.0.0.0") else self.host
        return f"http://{host}:{self._server.get_port()}"  # the bound port (0 or busy -> another)

    def show(self, title: str, scenes: list[StepScene], t: int = 0) -> None:
        """Replace the displayed episode and draw step t."""
        if not scenes:
            raise ValueError("show() needs at least one step")
        if not 0 <= t < len(scenes):
            raise ValueError(f"t={t} is outside the episode's steps 0..{len(scenes) - 1}")
        with self._lock:
            if self._server is None:
                raise RuntimeError("call start() before show()")
            self._scenes, self._title, self._t = list(scenes), title, t
            self._aim_camera(scenes[t])
            with self._server.atomic():
                self._slider.max = len(scenes) - 1
                self._slider.disabled = len(scenes) == 1
                self._slider.value = t  # its callback sees t == self._t and does not redraw
            self._draw(t)

    def stop(self) -> None:
        with self._lock:
            if self._server is not None:
                self._server.stop()
                self._server = None

    def _on_slider(self, _event) -> None:
        with self._lock:
            t = int(self._slider.value)
            if self._server is not None and t != self._t and 0 <= t < len(self._scenes):
                self._t = t
                self._draw(t)

    def _aim_camera(self, scene: StepScene) -> None:
        """Point new clients' camera (and "Reset View") at the scene, from the front-right."""
        points = scene.voxel_centers if len(scene.voxel_centers) else scene.predicted_position[None]
        low, high = points.min(axis=0), points.max(axis=0)
        size = max(float(np.max(high - low)), 0.3)
        center = (low + high) / 2
        self._server.initial_camera.look_at = center
        self._server.initial_camera.position = center + size * np.array([1.2, -0.9, 0.9])

    def _draw(self, t: int) -> None:
        """Draw step t into the existing nodes; the caller holds the lock."""
        scene = self._scenes[t]
        server = self._server
        with server.atomic():  # clients apply the whole step at once
            # The instance count changes between steps, so the voxel node is re-added under the
            # same name (viser replaces it in place): one message of ~35 bytes per voxel.
            n = len(scene.voxel_centers)
            server.scene.add_batched_meshes_simple(
                "/voxels", self._box.vertices, self._box.faces,
                batched_wxyzs=np.tile(np.float32([1, 0, 0, 0]), (n, 1)), batched_positions=scene.voxel_centers,
                batched_scales=np.full(n, scene.voxel_edge, dtype=np.float32), batched_colors=scene.voxel_colors,
                lod="off", cast_shadow=False, receive_shadow=False, visible=n > 0)
            self._draw_top(scene)
            self._predicted.update(scene.predicted_position, scene.predicted_quaternion, scene.predicted_gripper_open)
            has_expert = scene.expert_position is not None
            self._expert.update(scene.expert_position, scene.expert_quaternion, visible=has_expert)
            self._info.content = self._describe(scene, t)

    def _draw_top(self, scene: StepScene) -> None:
        k = len(scene.top_positions)
        p = scene.top_probabilities
        share = p / p.max() if k and p.max() > 0 else np.zeros(k, dtype=np.float32)  # (K,) in [0, 1]
        radius = scene.voxel_edge * (0.6 + 1.4 * np.sqrt(share))  # area grows with probability
        colors = TOP_LOW_COLOR + share[:, None] * (TOP_HIGH_COLOR - TOP_LOW_COLOR)  # (K, 3)
        self._server.scene.add_batched_meshes_simple(
            "/top", self._sphere.vertices, self._sphere.faces,
            batched_wxyzs=np.tile(np.float32([1, 0, 0, 0]), (k, 1)), batched_positions=scene.top_positions,
            batched_scales=radius.astype(np.float32), batched_colors=colors.astype(np.uint8),
            lod="off", cast_shadow=False, receive_shadow=False, visible=k > 0)

    def _describe(self, scene: StepScene, t: int) -> str:
        code = "none" if scene.skill_code is None else str(scene.skill_code)
        gripper = "open" if scene.predicted_gripper_open else "closed"
        lines = [f"**{self._title}**" if self._title else "", f"step {t} of {len(self._scenes)} (0..{len(self._scenes) - 1})", f"skill code: {code}",
                 f"predicted gripper: {gripper} (orange)"]
        if scene.expert_position is not None:
            lines.append("expert pose: green")
        if len(scene.top_probabilities):
            lines.append(f"top voxel p = {float(scene.top_probabilities.max()):.3f} (magenta)")
        if scene.title:
            lines.append(scene.title)
        return "\n\n".join(line for line in lines if line)
