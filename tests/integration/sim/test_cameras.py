"""Cameras: the observation contract, and depth lifted to the world lands on the object."""

import numpy as np

from sim.cameras import CAMERA_NAMES, depth_to_world
from sim.env import TaskEnv
from sim.geometry import TABLE_HEIGHT
from sim.objects import box
from sim.scene import Scene


def test_observation_contract():
    with TaskEnv("meat_off_grill") as env:
        obs = env.reset(0)
        obs.validate(image_size=128)
        for name in CAMERA_NAMES:
            frame = obs.cameras[name]
            assert frame.rgb.shape == (128, 128, 3) and frame.rgb.dtype == np.uint8
            assert frame.depth.dtype == np.float32
            assert np.allclose(frame.extrinsics[3], [0, 0, 0, 1])
            assert frame.rgb.std() > 5, f"{name} camera image is blank"
        assert obs.gripper_pose.shape == (7,) and obs.finger_positions.shape == (2,)
        assert obs.gripper_open == 1.0 and obs.timestep == 0


def _cube_points(frame, color):
    rgb = frame.rgb.astype(int)
    mask = np.all(np.abs(rgb - np.asarray(color) * 255) < 90, axis=-1)
    return depth_to_world(frame.depth, frame.intrinsics, frame.extrinsics)[mask]


def test_depth_back_projection_puts_a_known_cube_at_its_true_position():
    scene = Scene()
    try:
        scene.reset()  # the bare table and robot at home
        half = 0.03
        magenta, cyan = (1.0, 0.0, 1.0), (0.0, 1.0, 1.0)
        tcp, _ = scene.robot.tcp_pose()
        cubes = {  # one for the static cameras, one under the gripper for the wrist camera
            magenta: np.array([0.15, -0.12, TABLE_HEIGHT + half]),
            cyan: np.array([tcp[0], tcp[1], TABLE_HEIGHT + half]),
        }
        for color, center in cubes.items():
            box(scene.client, (half,) * 3, center, color, mass=0.0)
        frames = scene.render()
        for name, color in [
            ("front", magenta),
            ("left_shoulder", magenta),
            ("right_shoulder", magenta),
            ("wrist", cyan),
        ]:
            center = cubes[color]
            points = _cube_points(frames[name], color)
            assert len(points) > 10, f"{name} does not see the cube"
            # Every point of the cube's pixels lies on its surface (within 1 cm) ...
            outside = np.clip(np.abs(points - center) - half, 0, None)
            assert np.linalg.norm(outside, axis=1).max() < 0.01, name
            # ... and the visible faces surround its true centre.
            assert np.linalg.norm(points.mean(axis=0)[:2] - center[:2]) < 0.03, name
    finally:
        scene.close()
