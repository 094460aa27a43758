"""One step as the 3D view shows it: `StepScene`, a plain-array record (stored, or sent between
processes without pickle), and how it is built from what a bottom level read and predicted
(`scene_from_outputs`, whichever design) or from a voxel grid (`scene_from_voxels`)."""

from __future__ import annotations

import io
from dataclasses import MISSING, dataclass, fields

import numpy as np

FORMAT_VERSION = 1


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
    voxel_edges: np.ndarray | None = (
        None  # (N,) float32 per voxel, where they differ (a coarse and a fine grid)
    )
    bottom_level: str = ""  # the design whose input and heatmaps these are (model/bottom.py)
    coarse_positions: np.ndarray | None = None  # (K, 3) float32: a coarse level's top cells (c2f)
    coarse_probabilities: np.ndarray | None = None  # (K,) float32
    coarse_edge: float = 0.0  # the coarse level's cell edge, metres
    view_names: np.ndarray | None = None  # (V,) str: the virtual views (views)
    view_heatmaps: np.ndarray | None = None  # (V, R, R) float32: each view's translation probabilities
    view_bounds: np.ndarray | None = None  # (6,) the cube the views look at: x0 y0 z0 x1 y1 z1

    def __post_init__(self):
        # Normalise dtypes and check shapes once, so drawing and serialising can trust them.
        self.voxel_centers = _array(self.voxel_centers, np.float32, (-1, 3), "voxel_centers")
        self.voxel_colors = _array(self.voxel_colors, np.uint8, (-1, 3), "voxel_colors")
        if len(self.voxel_colors) != len(self.voxel_centers):
            raise ValueError(
                f"voxel_colors has {len(self.voxel_colors)} rows, voxel_centers {len(self.voxel_centers)}"
            )
        self.voxel_edge = float(self.voxel_edge)
        if not self.voxel_edge > 0:
            raise ValueError(f"voxel_edge must be positive, got {self.voxel_edge}")
        self.top_positions = _array(self.top_positions, np.float32, (-1, 3), "top_positions")
        self.top_probabilities = _array(self.top_probabilities, np.float32, (-1,), "top_probabilities")
        if len(self.top_probabilities) != len(self.top_positions):
            raise ValueError(
                f"top_probabilities has {len(self.top_probabilities)} values, "
                f"top_positions {len(self.top_positions)}"
            )
        self.predicted_position = _array(self.predicted_position, np.float64, (3,), "predicted_position")
        self.predicted_quaternion = _array(
            self.predicted_quaternion, np.float64, (4,), "predicted_quaternion"
        )
        self.predicted_gripper_open = bool(self.predicted_gripper_open)
        if (self.expert_position is None) != (self.expert_quaternion is None):
            raise ValueError("expert_position and expert_quaternion must be given together")
        if self.expert_position is not None:
            self.expert_position = _array(self.expert_position, np.float64, (3,), "expert_position")
            self.expert_quaternion = _array(self.expert_quaternion, np.float64, (4,), "expert_quaternion")
        self.skill_code = None if self.skill_code is None else int(self.skill_code)
        self.title = str(self.title)
        if self.voxel_edges is not None:
            self.voxel_edges = _array(self.voxel_edges, np.float32, (len(self.voxel_centers),), "voxel_edges")
        self.bottom_level = str(self.bottom_level)
        if (self.coarse_positions is None) != (self.coarse_probabilities is None):
            raise ValueError("coarse_positions and coarse_probabilities must be given together")
        if self.coarse_positions is not None:
            self.coarse_positions = _array(self.coarse_positions, np.float32, (-1, 3), "coarse_positions")
            self.coarse_probabilities = _array(
                self.coarse_probabilities, np.float32, (len(self.coarse_positions),), "coarse_probabilities"
            )
        self.coarse_edge = float(self.coarse_edge)
        if (self.view_names is None) != (self.view_heatmaps is None):
            raise ValueError("view_names and view_heatmaps must be given together")
        if self.view_names is not None:
            self.view_names = np.asarray(self.view_names, dtype=str).reshape(-1)
            self.view_heatmaps = _array(
                self.view_heatmaps, np.float32, (len(self.view_names), -1, -1), "view_heatmaps"
            )
            self.view_bounds = _array(self.view_bounds, np.float64, (6,), "view_bounds")

    @property
    def edges(self) -> np.ndarray:
        """(N,) every voxel's edge, metres."""
        if self.voxel_edges is not None:
            return self.voxel_edges
        return np.full(len(self.voxel_centers), self.voxel_edge, dtype=np.float32)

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
    centers, colors, edges = _occupied(grid, np.asarray(bounds, dtype=np.float64).reshape(6))
    return _scene(centers, colors, edges, action, trace, expert, title)


def scene_from_outputs(outputs: dict, model_config, action, trace, expert=None, title: str = "") -> StepScene:
    """What a bottom level read and predicted for one step (an agent's `last_outputs`, a batch of
    one), whichever design: the Perceiver's voxel grid; coarse-to-fine's fine voxels inside its crop
    and coarse voxels around it, with the coarse level's top cells; the virtual views' visible
    points, with each view's heatmap. model_config: the agent's ModelConfig."""
    import torch  # the service has torch already; imported here so the viewer alone stays light

    bounds = np.asarray(model_config.bounds, dtype=np.float64)
    design = model_config.policy
    if design == "views":
        centers, colors, edges = _view_points(outputs["views"][0].numpy(), bounds)
        scene = _scene(centers, colors, edges, action, trace, expert, title)
        scene.view_names, scene.view_bounds = np.asarray(model_config.views), bounds
        scene.view_heatmaps = (
            outputs["view_heatmaps"][0].flatten(1).softmax(-1).view_as(outputs["view_heatmaps"][0]).numpy()
        )
    elif design == "c2f":
        low = outputs["translation_low"][0].numpy().astype(np.float64)
        extent = float(model_config.c2f_extent)
        fine, fine_colors, fine_edges = _occupied(outputs["voxels"][0].numpy(), np.r_[low, low + extent])
        coarse, coarse_colors, coarse_edges = _occupied(outputs["coarse_voxels"][0].numpy(), bounds)
        outside = ~np.all((coarse >= low) & (coarse <= low + extent), axis=1)
        scene = _scene(
            np.r_[fine, coarse[outside]],
            np.r_[fine_colors, coarse_colors[outside]],
            np.r_[fine_edges, coarse_edges[outside]],
            action,
            trace,
            expert,
            title,
        )
        top = outputs["coarse"][:1].flatten(1).softmax(-1)[0].topk(min(10, outputs["coarse"][0].numel()))
        size = outputs["coarse"].shape[-1]
        cells = torch.stack(
            [top.indices // (size * size), (top.indices // size) % size, top.indices % size], -1
        )
        edge = (bounds[3:] - bounds[:3]) / size
        scene.coarse_positions = bounds[:3] + (cells.numpy() + 0.5) * edge
        scene.coarse_probabilities = top.values.numpy()
        scene.coarse_edge = float(edge.min())
    elif "voxels" in outputs:
        scene = scene_from_voxels(outputs["voxels"][0], bounds, action, trace, expert=expert, title=title)
    else:  # the image baseline reads no points: the poses and its heatmap's best cells alone
        scene = _scene(
            np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, dtype=np.float32), action, trace, expert, title
        )
    scene.bottom_level = design
    scene.__post_init__()
    return scene


def _occupied(grid: np.ndarray, bounds: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A (10, D, D, D) voxel grid over `bounds` -> the occupied cells' centres, colours (uint8) and edges."""
    edge = (bounds[3:] - bounds[:3]) / np.array(grid.shape[1:])
    index = np.argwhere(grid[9] > 0.5)
    rgb = grid[3:6, index[:, 0], index[:, 1], index[:, 2]].T
    return (
        bounds[:3] + (index + 0.5) * edge,
        np.clip(np.round((rgb + 1.0) * 127.5), 0, 255),
        np.full(len(index), float(edge.min()), dtype=np.float32),
    )


def _view_points(images: np.ndarray, bounds: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Virtual-view images (V, 10, R, R) -> the points they show (one per view-grid cell), colours, edges."""
    size = images.shape[-1]
    occupied = images[:, 7] > 0.5  # (V, R, R)
    unit = np.moveaxis(images[:, 4:7], 1, -1)[occupied]  # (M, 3) positions in [0, 1]
    rgb = np.moveaxis(images[:, 0:3], 1, -1)[occupied]
    cells, first = np.unique(np.clip((unit * size).astype(int), 0, size - 1), axis=0, return_index=True)
    edge = (bounds[3:] - bounds[:3]) / size
    return (
        bounds[:3] + (cells + 0.5) * edge,
        np.clip(np.round((rgb[first] + 1.0) * 127.5), 0, 255),
        np.full(len(cells), float(edge.min()), dtype=np.float32),
    )


def _scene(centers, colors, edges, action, trace, expert, title) -> StepScene:
    top = trace.translation_top
    return StepScene(
        voxel_centers=centers,
        voxel_colors=colors,
        voxel_edge=float(np.min(edges)) if len(edges) else 0.01,
        voxel_edges=edges if len(np.unique(edges)) > 1 else None,  # one grid: one edge says it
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
