"""The Viser 3D viewer: an episode's steps per view (a dashboard tab's own), scrubbed with a slider.

A step (backend/service/step_scene.py) shows the occupied voxels (one batched mesh of boxes,
coloured by their RGB), the translation heatmap's top voxels (spheres sized by probability), the
predicted gripper pose (a coordinate frame plus a two-finger glyph, open or closed) and, when known,
the expert's pose in another colour.
"""

from __future__ import annotations

import re
import threading
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
import trimesh
import viser

from backend.service.step_scene import StepScene

PREDICTED_COLOR = (255, 140, 0)  # orange
EXPERT_COLOR = (40, 200, 80)  # green
TOP_HIGH_COLOR = np.array([255, 0, 255], dtype=np.float32)  # magenta: the best voxel
TOP_LOW_COLOR = np.array([255, 230, 0], dtype=np.float32)  # yellow: the K-th
COARSE_COLOR = (0, 170, 255)  # light blue: a coarse level's top cells (c2f), drawn as translucent boxes
# Each virtual view's heatmap is drawn on the face of the scene's cube behind what its camera sees
# (model/views.py VIEWS: the image's two world axes and the axis it looks along, from which end).
VIEW_AXES = {
    "top": ((0, 1), 2, 1.0),
    "front": ((1, 2), 0, 1.0),
    "back": ((1, 2), 0, -1.0),
    "left": ((0, 2), 1, 1.0),
    "right": ((0, 2), 1, -1.0),
}

# Panda-like glyph in the gripper frame (metres): fingers along local y, approach along +z,
# fingertips at the TCP (the frame origin), as for panda_grasptarget in sim/robot.py.
FINGER_LENGTH, FINGER_THICKNESS, PALM_WIDTH = 0.045, 0.012, 0.11
FINGER_GAP = {True: 0.04, False: 0.008}  # half the finger spacing, open / closed


def _wxyz(quaternion_xyzw: np.ndarray) -> np.ndarray:
    x, y, z, w = quaternion_xyzw
    return np.array([w, x, y, z])


def _gripper_boxes(gripper_open: bool) -> np.ndarray:
    """Centres (3, 3) of the glyph's palm and two fingers in the gripper frame."""
    gap = FINGER_GAP[gripper_open]
    finger_z = -FINGER_LENGTH / 2
    palm_z = -FINGER_LENGTH - FINGER_THICKNESS / 2
    return np.array(
        [
            [0.0, 0.0, palm_z],
            [0.0, gap + FINGER_THICKNESS / 2, finger_z],
            [0.0, -gap - FINGER_THICKNESS / 2, finger_z],
        ]
    )


_GRIPPER_SCALES = np.array(
    [
        [FINGER_THICKNESS, PALM_WIDTH, FINGER_THICKNESS],  # palm
        [FINGER_THICKNESS, FINGER_THICKNESS, FINGER_LENGTH],  # fingers
        [FINGER_THICKNESS, FINGER_THICKNESS, FINGER_LENGTH],
    ]
)


class _Pose:
    """A gripper pose in one client's scene: a coordinate frame with a two-finger glyph under it."""

    def __init__(self, scene, name: str, color: tuple, box):
        self.frame = scene.add_frame(name, axes_length=0.08, axes_radius=0.004, origin_color=color)
        self.glyph = scene.add_batched_meshes_simple(
            f"{name}/gripper",
            box.vertices,
            box.faces,
            batched_wxyzs=np.tile([1.0, 0.0, 0.0, 0.0], (3, 1)),
            batched_positions=_gripper_boxes(True),
            batched_scales=_GRIPPER_SCALES,
            batched_colors=color,
            lod="off",
        )
        self.update((0, 0, 0), (0, 0, 0, 1), visible=False)

    def update(self, position, quaternion_xyzw, gripper_open: bool = True, visible: bool = True) -> None:
        # Property writes send only what changed (viser skips equal values).
        self.frame.visible = visible
        if visible:
            self.frame.position = np.asarray(position, dtype=np.float64)
            self.frame.wxyz = _wxyz(quaternion_xyzw)
            self.glyph.batched_positions = _gripper_boxes(gripper_open)


@dataclass
class _Episode:
    """What one view shows: an episode's steps and the step a show() asked for."""

    title: str
    scenes: list
    t: int
    serial: int  # grows with every show(), so a client can tell a new show from one it has drawn


VIEW_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
DEFAULT_VIEW = "default"
MAX_VIEWS = 64  # views nobody has shown for a while are forgotten (a closed tab's, mostly)
EMBEDDED_PANEL_PX = 250
DEFAULT_OPACITY = 0.6  # voxels translucent by default, so the poses inside the arm's voxels show


def check_view(view: str) -> str:
    if not isinstance(view, str) or not VIEW_ID.match(view):
        raise ValueError(f"a view id is 1-64 letters, digits, '-' or '_', got {view!r}")
    return view


class _ClientScene:
    """One browser tab: its own scene nodes and panel (step slider, top-k, voxel opacity), drawing
    the episode of the view the tab asked for. Every call holds the viewer's lock."""

    def __init__(self, viewer: Viewer, client, view: str):
        self.viewer, self.client, self.view = viewer, client, view
        self.t, self.serial = 0, -1
        gui, scene = client.gui, client.scene
        if view != DEFAULT_VIEW:  # a dashboard tab's frame: the panel docked beside the scene, never over it
            gui.main_panel.dock_right()
            gui.main_panel.set_width(EMBEDDED_PANEL_PX)
        self.info = gui.add_markdown("No episode shown yet.")
        self.slider = gui.add_slider("step", min=0, max=0, step=1, initial_value=0, disabled=True)
        self.top_k = gui.add_slider("heatmap top-k", min=1, max=1, step=1, initial_value=1, disabled=True)
        self.opacity = gui.add_slider(
            "voxel opacity", min=0.0, max=1.0, step=0.05, initial_value=DEFAULT_OPACITY
        )
        self.colour_bar = gui.add_html("")
        for control in (self.slider, self.top_k, self.opacity):
            control.on_update(self._on_control)
        self.predicted = _Pose(scene, "/predicted", PREDICTED_COLOR, viewer._box)
        self.expert = _Pose(scene, "/expert", EXPERT_COLOR, viewer._box)
        # The camera can be aimed only once the tab has reported its own (viser orients a camera
        # from its up direction, unknown before): until then an aim waits here.
        self.camera_known, self.pending_aim = False, None
        client.camera.on_update(self._on_camera)

    def _on_camera(self, _camera) -> None:
        with self.viewer._lock:
            self.camera_known = True
            if self.pending_aim is not None:
                aim, self.pending_aim = self.pending_aim, None
                self._apply_aim(*aim)

    def follow(self, episode: _Episode | None) -> None:
        """Show a view's episode if it is one this client has not drawn yet."""
        if episode is None or episode.serial == self.serial:
            return
        self.serial, self.t = episode.serial, episode.t
        k = max((len(s.top_positions) for s in episode.scenes), default=0)
        with self.client.atomic():
            self.slider.max = len(episode.scenes) - 1
            self.slider.disabled = len(episode.scenes) == 1
            self.slider.value = episode.t  # its callback sees t == self.t and does not redraw
            self.top_k.max = max(k, 1)
            self.top_k.value = max(k, 1)
            self.top_k.disabled = k <= 1
        self._aim_camera(episode.scenes[episode.t])
        self.draw()

    def _on_control(self, _event) -> None:
        with self.viewer._lock:
            episode = self.viewer._views.get(self.view)
            if episode is None or self.serial != episode.serial:
                return
            t = int(self.slider.value)
            if 0 <= t < len(episode.scenes):
                self.t = t
                self.draw()

    def _aim_camera(self, scene: StepScene) -> None:
        """Frame the workspace around the predicted pose: the voxels' middle 90% (stray points and
        the arm's far links do not push the camera away) plus the pose and the heatmap's top."""
        points = [scene.predicted_position[None], scene.top_positions]
        if len(scene.voxel_centers):
            points.append(np.quantile(scene.voxel_centers, [0.05, 0.95], axis=0))
        points = np.concatenate([np.asarray(p, dtype=np.float64).reshape(-1, 3) for p in points])
        low, high = points.min(axis=0), points.max(axis=0)
        size = max(float(np.max(high - low)), 0.25)
        center = (low + high) / 2
        aim = (center, center + size * np.array([1.05, -0.8, 0.8]))
        if self.camera_known:
            self._apply_aim(*aim)
        else:
            self.pending_aim = aim

    def _apply_aim(self, look_at, position) -> None:
        camera = self.client.camera
        camera.up_direction = (0.0, 0.0, 1.0)
        camera.position = position
        camera.look_at = look_at

    def draw(self) -> None:
        episode = self.viewer._views[self.view]
        scene, t = episode.scenes[self.t], self.t
        client, box = self.client, self.viewer._box
        with client.atomic():  # the tab applies the whole step at once
            # The instance count changes between steps, so the voxel node is re-added under the
            # same name (viser replaces it in place): one message of ~35 bytes per voxel.
            n = len(scene.voxel_centers)
            opacity = float(self.opacity.value)
            client.scene.add_batched_meshes_simple(
                "/voxels",
                box.vertices,
                box.faces,
                batched_wxyzs=np.tile(np.float32([1, 0, 0, 0]), (n, 1)),
                batched_positions=scene.voxel_centers,
                batched_scales=scene.edges,
                batched_colors=scene.voxel_colors,
                opacity=opacity if opacity < 1 else None,
                lod="off",
                cast_shadow=False,
                receive_shadow=False,
                visible=n > 0 and opacity > 0,
            )
            self._draw_top(scene)
            self._draw_levels(scene)
            self.predicted.update(
                scene.predicted_position, scene.predicted_quaternion, scene.predicted_gripper_open
            )
            has_expert = scene.expert_position is not None
            self.expert.update(scene.expert_position, scene.expert_quaternion, visible=has_expert)
            self.info.content = _describe(episode, scene, t)

    def _draw_levels(self, scene: StepScene) -> None:
        """The coarse level's top cells (c2f) and each virtual view's heatmap on its face (views)."""
        scene_api = self.client.scene
        k = 0 if scene.coarse_positions is None else min(len(scene.coarse_positions), int(self.top_k.value))
        if k:
            share = scene.coarse_probabilities[:k] / max(float(scene.coarse_probabilities[0]), 1e-9)
            scene_api.add_batched_meshes_simple(
                "/coarse",
                self.viewer._box.vertices,
                self.viewer._box.faces,
                batched_wxyzs=np.tile(np.float32([1, 0, 0, 0]), (k, 1)),
                batched_positions=scene.coarse_positions[:k],
                batched_scales=(scene.coarse_edge * (0.4 + 0.6 * share)).astype(np.float32),
                batched_colors=np.tile(np.uint8(COARSE_COLOR), (k, 1)),
                opacity=0.35,
                lod="off",
                cast_shadow=False,
                receive_shadow=False,
            )
        else:
            scene_api.add_batched_meshes_simple(
                "/coarse",
                self.viewer._box.vertices,
                self.viewer._box.faces,
                batched_wxyzs=np.zeros((0, 4), np.float32),
                batched_positions=np.zeros((0, 3), np.float32),
                visible=False,
            )
        names = [] if scene.view_names is None else list(scene.view_names)
        for name in VIEW_AXES:
            if name in names and scene.view_bounds is not None:
                image, position, wxyz, width, height = _view_image(
                    scene.view_heatmaps[names.index(name)], name, scene.view_bounds
                )
                scene_api.add_image(
                    f"/views/{name}",
                    image,
                    width,
                    height,
                    format="png",
                    wxyz=wxyz,
                    position=position,
                    cast_shadow=False,
                    receive_shadow=False,
                )
            else:
                scene_api.add_image(
                    f"/views/{name}", np.zeros((1, 1, 4), np.uint8), 0.01, 0.01, visible=False
                )

    def _draw_top(self, scene: StepScene) -> None:
        k = min(len(scene.top_positions), int(self.top_k.value))
        p = scene.top_probabilities[:k]  # best first
        share = p / p.max() if k and p.max() > 0 else np.zeros(k, dtype=np.float32)  # (K,) in [0, 1]
        radius = scene.voxel_edge * (0.6 + 1.4 * np.sqrt(share))  # area grows with probability
        colors = TOP_LOW_COLOR + share[:, None] * (TOP_HIGH_COLOR - TOP_LOW_COLOR)  # (K, 3)
        self.client.scene.add_batched_meshes_simple(
            "/top",
            self.viewer._sphere.vertices,
            self.viewer._sphere.faces,
            batched_wxyzs=np.tile(np.float32([1, 0, 0, 0]), (k, 1)),
            batched_positions=scene.top_positions[:k],
            batched_scales=radius.astype(np.float32),
            batched_colors=colors.astype(np.uint8),
            lod="off",
            cast_shadow=False,
            receive_shadow=False,
            visible=k > 0,
        )
        self.colour_bar.content = _colour_bar(p)


def _view_image(probabilities: np.ndarray, name: str, bounds: np.ndarray):
    """A view's (R, R) probabilities -> (RGBA image, centre, wxyz, width, height) of the picture on
    the face of the cube behind what the view's camera sees: its row axis and column axis the
    view's two world axes, transparent where the view put no probability."""
    from matplotlib import colormaps

    (row, column), along, sign = VIEW_AXES[name]
    share = probabilities / max(float(probabilities.max()), 1e-12)
    image = (colormaps["magma"](share) * 255).astype(np.uint8)
    image[..., 3] = (255 * np.sqrt(share)).astype(np.uint8)
    low, high = bounds[:3], bounds[3:]
    centre = (low + high) / 2
    centre[along] = low[along] if sign > 0 else high[along]  # the far face, as seen from the camera
    # the picture's x (left to right) along the column axis, its y (up) against the row axis
    x_axis, y_axis = np.eye(3)[column], -np.eye(3)[row]
    rotation = np.stack([x_axis, y_axis, np.cross(x_axis, y_axis)], axis=1)
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(rotation).as_quat()
    return image, centre, (w, x, y, z), float(high[column] - low[column]), float(high[row] - low[row])


def _colour_bar(p: np.ndarray) -> str:
    """The heatmap spheres' scale: yellow (the K-th shown) to magenta (the best voxel)."""
    if not len(p):
        return ""
    low, high = (f"#{int(c[0]):02x}{int(c[1]):02x}{int(c[2]):02x}" for c in (TOP_LOW_COLOR, TOP_HIGH_COLOR))
    voxels = f"top {len(p)} voxel" + ("s" if len(p) > 1 else "")
    return (
        f'<div style="font-size:12px">heatmap probability, {voxels}'
        f'<div style="height:10px;margin:3px 0;background:linear-gradient(to right,{low},{high})"></div>'
        f'<div style="display:flex;justify-content:space-between"><span>p {float(p.min()):.3f}</span>'
        f"<span>p {float(p.max()):.3f}</span></div></div>"
    )


def _describe(episode: _Episode, scene: StepScene, t: int) -> str:
    code = "none" if scene.skill_code is None else str(scene.skill_code)
    gripper = "open" if scene.predicted_gripper_open else "closed"
    n = len(episode.scenes)
    lines = [
        f"**{episode.title}**" if episode.title else "",
        f"step {t} of {n} (0..{n - 1})",
        f"skill code: {code}",
        f"predicted gripper: {gripper} (orange)",
    ]
    if scene.expert_position is not None:
        lines.append("expert pose: green")
    if scene.bottom_level:
        from model.config import POLICY_NAMES

        lines.append(f"bottom level: {POLICY_NAMES.get(scene.bottom_level, scene.bottom_level)}")
    if len(scene.top_probabilities):
        lines.append(f"top cell p = {float(scene.top_probabilities.max()):.3f} (magenta)")
    if scene.coarse_positions is not None:
        lines.append("coarse level's top cells: light blue boxes (the fine grid sits around the best)")
    if scene.view_names is not None:
        lines.append(
            "each view's heatmap: on the cube's face behind it (" + ", ".join(scene.view_names) + ")"
        )
    if scene.title:
        lines.append(scene.title)
    return "\n\n".join(line for line in lines if line)


class Viewer:
    """A Viser server whose browser tabs each show their own view.

    A view is an episode put there by show(view=...); a tab opens url_for(view) and sees that
    view (the view's id rides on the websocket's path, the one thing viser's client lets a page
    choose). Each tab keeps its own step slider, top-k and opacity, so scrubbing in one tab never
    moves another; tabs on the same view follow its show()s."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8080):
        self.host, self.port = host, port
        self._server: viser.ViserServer | None = None
        # Re-entrant: a control's value set from follow() runs its on_update callback in the same
        # thread. Callbacks also run on viser's thread pool, show() on FastAPI's.
        self._lock = threading.RLock()
        self._views: OrderedDict[str, _Episode] = OrderedDict()  # least recently shown first
        self._clients: dict[int, _ClientScene] = {}
        self._serial = 0
        self._box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))  # scaled per instance
        self._sphere = trimesh.creation.icosphere(subdivisions=1, radius=1.0)

    def start(self) -> None:
        with self._lock:
            if self._server is not None:
                return
            server = viser.ViserServer(
                host=self.host, port=self.port, label="Ex-PerAct viewer", verbose=False
            )
            server.scene.set_up_direction("+z")  # the simulator's world is z-up
            # No HDRI environment and no shadow pass: voxels keep their true RGB, and a frame
            # without a GPU (software WebGL) costs ~20 ms instead of ~800 ms at 5,000 voxels.
            server.scene.configure_environment_map(None)
            server.scene.configure_default_lights(cast_shadow=False)
            # A small panel docked at the side, so inside the dashboard's frame it leaves the scene in view.
            server.gui.configure_theme(control_width="small", show_share_button=False)
            server.on_client_connect(self._on_connect)
            server.on_client_disconnect(self._on_disconnect)
            self._server = server

    @property
    def url(self) -> str:
        """The default view's page."""
        if self._server is None:
            raise RuntimeError("the viewer is not started")
        host = "127.0.0.1" if self.host in ("", "0.0.0.0") else self.host
        return f"http://{host}:{self._server.get_port()}"  # the bound port (0 or busy -> another)

    def url_for(self, view: str = DEFAULT_VIEW) -> str:
        """The page that shows `view`: viser's client connects to the websocket the URL names."""
        check_view(view)
        if view == DEFAULT_VIEW:
            return self.url
        return f"{self.url}/?websocket={self.url.replace('http://', 'ws://')}/view/{view}"

    def show(self, title: str, scenes: list[StepScene], t: int = 0, view: str = DEFAULT_VIEW) -> None:
        """Put an episode in `view` at step t; the tabs showing that view draw it."""
        check_view(view)
        if not scenes:
            raise ValueError("show() needs at least one step")
        if not 0 <= t < len(scenes):
            raise ValueError(f"t={t} is outside the episode's steps 0..{len(scenes) - 1}")
        with self._lock:
            if self._server is None:
                raise RuntimeError("call start() before show()")
            self._serial += 1
            self._views[view] = _Episode(title, list(scenes), t, self._serial)
            self._views.move_to_end(view)
            while len(self._views) > MAX_VIEWS:
                self._views.popitem(last=False)
            for client in list(self._clients.values()):
                if client.view == view:
                    client.follow(self._views[view])

    def stop(self) -> None:
        with self._lock:
            if self._server is not None:
                self._server.stop()
                self._server = None
                self._clients.clear()

    def _on_connect(self, client) -> None:
        view = _view_of(self._server, client)
        with self._lock:
            scene = _ClientScene(self, client, view)
            self._clients[client.client_id] = scene
            scene.follow(self._views.get(view))

    def _on_disconnect(self, client) -> None:
        with self._lock:
            self._clients.pop(client.client_id, None)


def _view_of(server: viser.ViserServer, client) -> str:
    """The view a tab asked for: the websocket's path, /view/ID (see Viewer.url_for).

    Viser does not hand its client handles the request they connected with, so this reads it
    from the websocket server's live connections (viser is pinned below 2 in pyproject.toml,
    and tests/e2e/service/test_viewer.py fails if the path stops arriving). A page opened
    without one shows the default view."""
    connection = getattr(getattr(server, "_websock_server", None), "_live_connections", {}).get(
        client.client_id
    )
    path = getattr(getattr(connection, "request", None), "path", "") or ""
    match = re.match(r"^/view/([^/?#]+)", path)
    return match.group(1) if match and VIEW_ID.match(match.group(1)) else DEFAULT_VIEW
