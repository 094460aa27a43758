"""The agent that acts: load a checkpoint, keep the observation history, return actions with
their skill trace (the code, distances to every codebook entry, the top translation voxels,
per-head confidences), optionally with a forced skill code (the "what if this skill" probe).

At run time the top level sees one observation per keyframe step, so the current snippet
holds just the current observation and the vote is its code (in training, several
observations sampled within the snippet vote).
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from model.checkpoint import decoding_of, load_checkpoint
from model.config import LOCAL_MEAN_READOUTS, READOUTS, SHIFTED_READOUTS, Config, check_grasp_axis
from model.inputs import (MAX_HISTORY, camera_arrays, closed_on_nothing, history_tensors, image_stack, point_cloud,
                          proprio_vector)
from model.network import Batch, ExPerActNet
from model.policy import offset_at
from model.targets import (bins_to_quaternion, fine_heatmap, fine_mean_position, grid_probabilities,
                           half_voxel_shift, hover_back, hover_height, index_to_position, local_mean_position)
from model.text import TextEncoder, TextEncoderMismatchError, load_text_encoder
from model.voxel import Voxelizer
from sim.actions import Action
from sim.observation import Observation

MAX_INSTRUCTION_CHARS = 500
TOP_VOXELS = 10
# A keyframe action never leaves the arm where it is: in the expert's demos (data/demos, 649
# keyframes) every keyframe that keeps the gripper state and turns less than NO_OP_DEGREES moves
# at least 7 cm. An action that does none of the three is a no-op the agent can repeat forever
# (docs/results.md, "The agent stays where it is after a lift"); with `no_op_radius` set, the
# agent then acts on the heatmap's best voxel farther than that from the gripper instead.
NO_OP_DEGREES = 10.0
# Every grasp of the expert's demos (data/demos: 82, six tasks) lies on its approach's axis, the
# gripper's z, 10 or 12 cm ahead of it. With `grasp_axis` set (a spread in metres), a grasp step (the
# gripper open in the observation, the action closing it) reads the heatmap under that prior: each
# voxel's log-probability less (distance from the gripper's axis)^2 / (2 grasp_axis^2), only voxels
# from GRASP_AXIS_BEHIND behind the gripper to GRASP_AXIS_REACH ahead of it (docs/results.md,
# "A grasp follows its approach").
GRASP_AXIS_BEHIND = 0.02
GRASP_AXIS_REACH = 0.20


@dataclass
class SkillTrace:
    code: int | None  # None when the model has no skill level
    forced: bool
    distances: list[float]  # to every codebook entry
    translation_top: list[dict]  # {"position": [x, y, z], "probability": p}, best first
    confidences: dict[str, float]  # max probability of each head
    timestep: int
    history_codes: list[int] = field(default_factory=list)
    no_op_avoided: bool = False  # the decoded action was a no-op and was moved (Agent.no_op_radius)
    grasp_axis_prior: bool = False  # a grasp step: read under the approach-axis prior (Agent.grasp_axis)
    hover_m: float = 0.0  # metres the action lies from the heatmap's voxel (ModelConfig.hover_heights, hover_axis)

    def to_dict(self) -> dict:
        return asdict(self)


class Agent:
    def __init__(self, net: ExPerActNet, config: Config, encoder: TextEncoder, source: str = "memory",
                 trained_steps: int = 0, readout: str = "argmax", no_op_radius: float = 0.0,
                 grasp_axis: float = 0.0):
        if readout not in READOUTS:
            raise ValueError(f"unknown readout {readout!r}; choose from {READOUTS}")
        if readout in SHIFTED_READOUTS and config.model.policy != "perceiver":
            raise ValueError(f"the {readout} readout shifts the voxel grid's scene: this policy reads no voxels")
        if not no_op_radius >= 0:
            raise ValueError(f"no_op_radius must be >= 0 metres, got {no_op_radius}")
        if why := encoder.mismatch(config.model):
            raise TextEncoderMismatchError(why)
        self.readout = readout
        self.no_op_radius = float(no_op_radius)  # 0: act on the heatmap's best voxel always (PerAct)
        self.grasp_axis = check_grasp_axis(grasp_axis)  # 0: a grasp reads the heatmap as any step does (PerAct)
        self.net = net.eval()
        self.config = config
        self.encoder = encoder
        self.voxelizer = Voxelizer(config.model.bounds, config.model.voxel_size)
        self._centre_cache: torch.Tensor | None = None
        d = config.model.voxel_size
        self._voxels = torch.empty(1, 10, d, d, d)  # reused every step (see Voxelizer)
        self._cloud: tuple[torch.Tensor, torch.Tensor] | None = None  # the last observation's points, colours
        # shift_mean, shift_press: the grid twice as fine their two heatmaps are combined on (model/targets.py)
        shifted = readout in SHIFTED_READOUTS
        self._fine = Voxelizer(config.model.bounds, 2 * d) if shifted else None
        self._shifted_voxels = torch.empty(1, 10, d, d, d) if shifted else None  # its second grid
        self._fine_centre_cache: torch.Tensor | None = None
        self.source = source
        self.trained_steps = trained_steps
        self.reset()

    @classmethod
    def load(cls, path: str | Path, encoder: TextEncoder | None = None, readout: str | None = None,
             no_op_radius: float = 0.0, grasp_axis: float | None = None) -> "Agent":
        """Load a checkpoint; the text encoder must be the one it was trained with. `readout` and
        `grasp_axis` None are the checkpoint's own (`experact export --readout --grasp-axis`;
        argmax and off when it names none)."""
        state = load_checkpoint(path)
        config = Config.from_dict(state["config"])
        encoder = encoder or load_text_encoder(config.model, state["text_encoder"])
        encoder.check(state["text_encoder"])
        net = ExPerActNet(config.model)
        net.load_state_dict(state["weights"])
        decoding = decoding_of(state)
        return cls(net, config, encoder, source=str(path), trained_steps=int(state["provenance"]["steps"]),
                   readout=readout or decoding["readout"], no_op_radius=no_op_radius,
                   grasp_axis=decoding["grasp_axis"] if grasp_axis is None else grasp_axis)

    def reset(self) -> None:
        """Forget the episode: a new instruction and scene follow."""
        self.history: list[tuple[torch.Tensor, torch.Tensor, int]] = []
        self.codes: list[int] = []
        self.timestep = 0

    @property
    def last_voxels(self) -> torch.Tensor:
        """(10, D, D, D): the voxel grid of the last observation acted on (overwritten by the next)."""
        return self._voxels[0]

    @property
    def codebook_size(self) -> int:
        return self.config.model.codebook_size if self.config.model.use_skill else 0

    def _check(self, observation: Observation, instruction: str, force_code: int | None) -> None:
        if not isinstance(instruction, str) or not instruction.strip():
            raise ValueError("the instruction is empty")
        if len(instruction) > MAX_INSTRUCTION_CHARS:
            raise ValueError(f"the instruction has {len(instruction)} characters; at most {MAX_INSTRUCTION_CHARS}")
        observation.validate(image_size=self.config.model.image_size)
        if force_code is not None:
            if not self.config.model.use_skill:
                raise ValueError("this model has no skill level (use_skill is off): a code cannot be forced")
            if not 0 <= int(force_code) < self.codebook_size:
                raise ValueError(f"skill code {force_code} out of range: the codebook has codes "
                                 f"0..{self.codebook_size - 1}")

    @torch.no_grad()
    def act(self, observation: Observation, instruction: str, force_code: int | None = None,
            ban_codes: tuple[int, ...] = ()) -> tuple[Action, SkillTrace]:
        """The next keyframe action. `force_code` puts that code into the bottom level; a code in
        `ban_codes` is replaced by the nearest allowed one (both are interventions: the trace
        says `forced`)."""
        self._check(observation, instruction, force_code)
        if ban_codes and (force_code is not None or not set(range(self.codebook_size)) - set(ban_codes)):
            raise ValueError("ban_codes needs a skill level, no forced code, and at least one code left")
        batch = self.observe(observation, instruction)
        forced = torch.tensor([int(force_code)]) if force_code is not None else None
        outputs, skill = self._forward(batch, forced)
        if ban_codes and int(skill.vote[0]) in ban_codes:
            distances = skill.distances[0, -1].clone()
            distances[list(ban_codes)] = float("inf")
            force_code = int(distances.argmin())
            outputs, skill = self._forward(batch, torch.tensor([force_code]))
        action, trace = self._decode(outputs, skill, force_code, observation)
        self.timestep += 1
        return action, trace

    @torch.no_grad()
    def what_if(self, observation: Observation, instruction: str) -> dict:
        """The intervention probe for the current step: the action under the agent's own code
        and under every code forced in turn, with how far each is from the agent's own
        (translation metres, rotation degrees, gripper flip). The history is left untouched."""
        if not self.config.model.use_skill:
            raise ValueError("this model has no skill level (use_skill is off): there are no codes to force")
        self._check(observation, instruction, None)
        with self.probing():
            batch = self.observe(observation, instruction)
            outputs, skill = self._forward(batch)
            own, own_trace = self._decode(outputs, skill, None, observation)
            rows = []
            for code in range(self.codebook_size):
                forced_outputs, forced_skill = self._forward(batch, torch.tensor([code]))
                action, _ = self._decode(forced_outputs, forced_skill, code, observation)
                rows.append({"code": code, "action": action.to_dict(), **action_delta(own, action)})
        return {"own": {"code": own_trace.code, "action": own.to_dict()}, "codes": rows}

    def _forward(self, batch: Batch, force_code: torch.Tensor | None = None) -> tuple[dict, object]:
        """The network on the observation `observe` built; for the shift_mean readout (shift_press:
        only where a gripper closed on nothing stays closed) also the translation heatmap of the
        same step with the scene shifted by half a voxel, from the policy alone (the top level sees
        camera images, not voxels: its code stands for both)."""
        if self.readout not in SHIFTED_READOUTS:
            return self.net(batch, force_code=force_code)
        lang_tokens, skill, skill_output = self.net.top_level(batch, force_code)
        outputs = self.net.bottom_level(batch, lang_tokens, skill)
        if self.readout == "shift_press" and not self._presses(batch, outputs):
            return outputs, skill_output
        points, colors = self._cloud
        voxels = self.voxelizer((points + half_voxel_shift(self.voxelizer))[None], colors[None],
                                out=self._shifted_voxels)
        outputs["translation_shifted"] = self.net.bottom_level(replace(batch, voxels=voxels), lang_tokens,
                                                               skill)["translation"]
        return outputs, skill_output

    @staticmethod
    def _presses(batch: Batch, outputs: dict) -> bool:
        """The gripper was closed on nothing in the observation and the action keeps it closed."""
        return bool(closed_on_nothing(batch.proprio)[0]) and int(outputs["gripper"][0].argmax()) == 0

    @contextmanager
    def probing(self):
        """Whatever runs inside leaves the episode's history as it was (for probes)."""
        saved = (list(self.history), list(self.codes), self.timestep)
        try:
            yield self
        finally:
            self.history, self.codes, self.timestep = saved

    def advance(self, observation: Observation, code: int | None = None) -> None:
        """Take in an observation as if the agent had acted on it with `code`: replaying a
        logged episode rebuilds the history the agent had at a later step."""
        observation.validate(image_size=self.config.model.image_size)
        self._remember(camera_arrays(observation), observation)
        if code is not None:
            self.codes.append(int(code))
        self.timestep += 1

    def observe(self, observation: Observation, instruction: str) -> Batch:
        """Add the observation to the history and build the network input (a batch of one)."""
        cfg = self.config.model
        cameras = camera_arrays(observation)
        proprio = self._remember(cameras, observation)
        images, proprios, times = history_tensors([h[0] for h in self.history], [h[1] for h in self.history],
                                                  [h[2] for h in self.history], cfg.skill_image_size)
        points, colors = point_cloud(cameras)
        self._cloud = (points, colors)
        tokens, mask = self.encoder.encode([instruction])
        steps = len(self.history)
        batch = Batch(
            voxels=self.voxelizer(points[None], colors[None], out=self._voxels), proprio=proprio[None],
            lang_tokens=tokens,
            lang_mask=mask, history_images=images[None], history_proprio=proprios[None],
            history_timesteps=times[None], history_mask=torch.ones(1, steps, dtype=torch.bool),
            vote_mask=torch.arange(steps)[None] == steps - 1,
        )
        return batch

    def _remember(self, cameras: dict, observation: Observation) -> torch.Tensor:
        """Append the observation to the top level's history; its proprioception vector."""
        cfg = self.config.model
        proprio = proprio_vector(observation.gripper_open, observation.finger_positions, self.timestep,
                                 cfg.max_timestep)
        self.history = (self.history + [(image_stack(cameras), proprio, self.timestep)])[-MAX_HISTORY:]
        return proprio

    def _decode(self, outputs: dict, skill, force_code, observation: Observation) -> tuple[Action, SkillTrace]:
        cfg = self.config.model
        translation = outputs["translation"].flatten(1).softmax(-1)[0]
        top = translation.topk(TOP_VOXELS)
        positions = self._positions(outputs, top.indices)  # the trace's top voxels
        rotation = outputs["rotation"].softmax(-1)[0]  # (3, bins)
        gripper = outputs["gripper"].softmax(-1)[0]
        collision = outputs["collision"].softmax(-1)[0]
        quaternion = bins_to_quaternion(rotation.argmax(-1).numpy(), cfg.rotation_bins)
        hover = self._hover(outputs)
        lift = hover * hover_back(cfg.hover_axis, quaternion)[0]  # up, or back along the gripper's approach axis
        prior = self._grasp_prior(observation) if self._reads_grasp_prior(observation, gripper) else None
        action = Action.make(self._target(outputs, lift, prior=prior).tolist(), quaternion,
                             gripper_open=bool(gripper.argmax() == 1), ignore_collisions=bool(collision.argmax() == 1))
        avoided = self.no_op_radius > 0 and _is_no_op(action, observation, self.no_op_radius)
        if avoided:
            gripper_at = torch.as_tensor(observation.gripper_pose[:3], dtype=torch.float32)
            target = self._target(outputs, lift, away_from=gripper_at, prior=prior)
            action = Action.make(target.tolist(), action.quaternion, action.gripper_open, action.ignore_collisions)
        code, distances = None, []
        if skill is not None:
            code = int(force_code) if force_code is not None else int(skill.vote[0])
            distances = skill.distances[0, -1].tolist()
            self.codes.append(code)
        trace = SkillTrace(
            code=code, forced=force_code is not None, distances=distances,
            translation_top=[{"position": p.tolist(), "probability": float(q)} for p, q in zip(positions, top.values)],
            confidences={"translation": float(top.values[0]), "rotation": float(rotation.max(-1).values.mean()),
                         "gripper": float(gripper.max()), "collision": float(collision.max()),
                         **({"hover": float(outputs["hover"].softmax(-1)[0].max())} if "hover" in outputs else {})},
            timestep=self.timestep, history_codes=list(self.codes), no_op_avoided=avoided,
            grasp_axis_prior=prior is not None, hover_m=hover,
        )
        return action, trace

    def _reads_grasp_prior(self, observation: Observation, gripper: torch.Tensor) -> bool:
        """A grasp step with the prior on: the gripper open in the observation, the action closing it."""
        return self.grasp_axis > 0 and float(observation.gripper_open) > 0.5 and int(gripper.argmax()) == 0

    def _grasp_prior(self, observation: Observation):
        """The approach-axis prior of a grasp from the gripper's pose: a function of (N, 3) voxel
        centres to their log-prior, -inf outside the reach (see GRASP_AXIS_REACH)."""
        pose = np.asarray(observation.gripper_pose, dtype=float)
        origin = torch.as_tensor(pose[:3], dtype=torch.float32)
        axis = torch.as_tensor(Rotation.from_quat(pose[3:]).apply([0.0, 0.0, 1.0]), dtype=torch.float32)

        def log_prior(centres: torch.Tensor) -> torch.Tensor:
            rel = centres - origin
            along = rel @ axis
            off_axis = (rel - along[:, None] * axis).norm(dim=-1)
            reach = (along >= -GRASP_AXIS_BEHIND) & (along <= GRASP_AXIS_REACH)
            return (-off_axis.square() / (2 * self.grasp_axis ** 2)).masked_fill(~reach, float("-inf"))
        return log_prior

    def _target(self, outputs: dict, lift: torch.Tensor, away_from: torch.Tensor | None = None,
                prior=None) -> torch.Tensor:
        """(3,) the position the agent acts on (`readout`) for the heatmap's best voxel, or with
        `away_from` (3,) its best farther than no_op_radius from there, moved by `lift` (3,): the
        predicted hover height (`_hover`) along the hover's direction. `prior` (`_grasp_prior`)
        adds its log-prior to the heatmap's before the best is taken (where it leaves any voxel)."""
        if "translation_shifted" in outputs:  # the best fine cell of the two heatmaps (model/targets.py)
            heat = fine_heatmap(grid_probabilities(outputs["translation"][:1]),
                                grid_probabilities(outputs["translation_shifted"][:1]))
            scores = heat.flatten(1)[0]
            if prior is not None and bool(torch.isfinite(log_prior := prior(self._fine_centres)).any()):
                scores = scores * log_prior.exp()  # probabilities here: the prior multiplies
            if away_from is not None:
                scores = scores.masked_fill((self._fine_centres - away_from).norm(dim=-1) <= self.no_op_radius, -1.0)
            return fine_mean_position(self._fine, heat, scores.argmax()[None])[0] + lift
        scores = outputs["translation"].flatten(1)[0]
        if prior is not None and bool(torch.isfinite(log_prior := prior(self._centres)).any()):
            scores = scores + log_prior  # logits: the log-prior adds
        if away_from is not None:
            scores = scores.masked_fill((self._centres - away_from).norm(dim=-1) <= self.no_op_radius, float("-inf"))
        flat = scores.argmax()[None]
        if self.readout in LOCAL_MEAN_READOUTS:  # the heatmap alone (an offset head is then not used)
            position = local_mean_position(self.voxelizer, outputs["translation"][:1], flat)[0]
        else:
            position = self._positions(outputs, flat)[0]
        return position + lift

    def _hover(self, outputs: dict) -> float:
        """Metres the action lies from the heatmap's position: the predicted hover height."""
        if "hover" not in outputs:
            return 0.0
        return float(hover_height(self.config.model.hover_heights, outputs["hover"][:1].argmax(-1))[0])

    def _positions(self, outputs: dict, flat: torch.Tensor) -> torch.Tensor:
        """(K,) flat voxel indices -> (K, 3) their centres, plus the offset head's sub-voxel offset."""
        positions = index_to_position(self.voxelizer, flat)
        if "offset" in outputs:  # where in each voxel the target lies
            positions = positions + offset_at(outputs["offset"], flat[None])[0] * self.voxelizer.voxel_size
        return positions

    @property
    def _fine_centres(self) -> torch.Tensor:
        """((2D)^3, 3) every fine cell's centre (shift_mean; built once, when the no-op rule or the
        grasp prior needs it)."""
        if self._fine_centre_cache is None:
            self._fine_centre_cache = index_to_position(self._fine, torch.arange(self._fine.size ** 3))
        return self._fine_centre_cache

    @property
    def _centres(self) -> torch.Tensor:
        """(D^3, 3) every voxel's centre, flat-index order (built once)."""
        if self._centre_cache is None:
            self._centre_cache = index_to_position(self.voxelizer, torch.arange(self.config.model.voxel_size ** 3))
        return self._centre_cache


def _is_no_op(action: Action, observation: Observation, radius: float) -> bool:
    """An action that moves less than `radius`, turns less than NO_OP_DEGREES and keeps the gripper state."""
    pose = observation.gripper_pose
    delta = action_delta(Action.make(pose[:3], pose[3:], float(observation.gripper_open) > 0.5), action)
    return delta["translation_m"] < radius and delta["rotation_deg"] < NO_OP_DEGREES and not delta["gripper_flip"]


def action_delta(a: Action, b: Action) -> dict:
    """How far action b is from action a: translation (m), rotation (degrees), gripper flip."""
    rotation = Rotation.from_quat(a.quaternion).inv() * Rotation.from_quat(b.quaternion)
    return {"translation_m": float(np.linalg.norm(np.subtract(b.position, a.position))),
            "rotation_deg": float(np.degrees(rotation.magnitude())),
            "gripper_flip": bool(a.gripper_open != b.gripper_open)}
