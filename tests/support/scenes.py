"""A StepScene of random voxels and poses, for the viewer's tests of every tier."""

import numpy as np

from backend.service.step_scene import StepScene


def make_scene(n_voxels: int = 50, seed: int = 0, expert: bool = True, code: int | None = 4) -> StepScene:
    rng = np.random.default_rng(seed)
    return StepScene(
        voxel_centers=rng.uniform(-0.3, 0.7, (n_voxels, 3)).astype(np.float32),
        voxel_colors=rng.integers(0, 256, (n_voxels, 3), dtype=np.uint8),
        voxel_edge=0.01,
        top_positions=rng.uniform(0.0, 0.5, (5, 3)).astype(np.float32),
        top_probabilities=np.float32([0.5, 0.2, 0.1, 0.05, 0.01]),
        predicted_position=np.array([0.1, 0.0, 0.8]),
        predicted_quaternion=np.array([1.0, 0.0, 0.0, 0.0]),
        predicted_gripper_open=bool(seed % 2),
        expert_position=np.array([0.12, 0.01, 0.79]) if expert else None,
        expert_quaternion=np.array([1.0, 0.0, 0.0, 0.0]) if expert else None,
        skill_code=code,
        title=f"step {seed}: open the drawer",
    )
