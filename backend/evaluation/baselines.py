"""The agents an evaluation sets a trained one beside: the scripted expert, the expert snapped to a
configuration's action grid (the ceiling that grid puts on any agent), and random poses (the floor)."""

from __future__ import annotations

import numpy as np

from sim.actions import Action
from sim.env import TaskEnv
from sim.geometry import SCENE_BOUNDS


class OracleAgent:
    """The scripted expert replayed as keyframe actions (it reads the live scene, as it does
    when recording demos); `StopIteration` when its waypoints are used up."""

    needs_observation = False  # so episodes skip rendering the cameras

    def __init__(self, env: TaskEnv):
        self.env = env
        self.waypoints = None

    def reset(self) -> None:
        self.waypoints = self.env.expert()

    def act(self, observation, instruction):
        return next(self.waypoints).action, None


class DiscretizedOracleAgent(OracleAgent):
    """The scripted expert with each action snapped to what an agent of a configuration (a spec, or
    a checkpoint's own) can output: the centre of its bottom level's finest cell holding the
    position (`snap`: a voxel, the fine cell around a perfect coarse choice, a view's pixel cell)
    and the nearest rotation bin per Euler axis. Its success is the ceiling the action
    representation puts on any agent of that configuration."""

    def __init__(self, env: TaskEnv, source: str):
        from model.checkpoint import config_of
        from model.network import bottom_level_of

        super().__init__(env)
        model = config_of(source).model
        self.bottom_level = bottom_level_of(model)
        self.rotation_bins = model.rotation_bins

    def act(self, observation, instruction):
        import torch

        from model.targets import bins_to_quaternion, quaternion_to_bins

        action = next(self.waypoints).action
        position = self.bottom_level.snap(torch.tensor([action.position], dtype=torch.float32))[0].numpy()
        quaternion = bins_to_quaternion(
            quaternion_to_bins(action.quaternion, self.rotation_bins), self.rotation_bins
        )
        return Action.make(position, quaternion, action.gripper_open, action.ignore_collisions), None


class RandomAgent:
    """Uniform random poses in the scene bounds, random gripper state: a floor for the table."""

    needs_observation = False

    def __init__(self, seed: int = 0):
        self.rng = np.random.default_rng(seed)

    def reset(self) -> None:
        pass

    def act(self, observation, instruction):
        low, high = np.asarray(SCENE_BOUNDS[:3]), np.asarray(SCENE_BOUNDS[3:])
        quaternion = self.rng.normal(size=4)
        action = Action.make(
            self.rng.uniform(low, high), quaternion, bool(self.rng.integers(2)), bool(self.rng.integers(2))
        )
        return action, None
