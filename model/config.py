"""Every setting of the agent and its training, in one place.

`paper` is the Ex-PerAct/PerAct size (100^3 voxels, 512 latents x 512, 6 layers); `cpu` is
the default chosen to train on a 2-core machine. The ablation rows of the paper's Table 1 are
switches on the same configuration (`use_language`, `use_skill`, `multi_language`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace

from sim.geometry import SCENE_BOUNDS


POLICIES = ("perceiver", "image_bc")
LANGUAGE_POOLS = ("mean", "attention")
LR_SCHEDULES = ("constant", "cosine")
TEXT_FEATURES = ("tower", "embedding", "both")  # where model/text.py reads CLIP's language features
# The text encoders (model/text.py) and their features a token: MiniLM is pretrained and installs
# with pip; CLIP needs its weights on disk; "clip-random" is CLIP's tower seeded at random (tests,
# comparisons, and the agents trained before MiniLM).
TEXT_ENCODERS = {"minilm": 384, "clip": 512, "clip-random": 512}
HOVER_AXES = ("up", "gripper")  # ModelConfig.hover_axis
# How model/agent.py reads the action's position from the translation heatmap: the best voxel's
# centre (PerAct), or the probability-weighted mean of the centres around it, a sub-voxel position
# (`local_mean_position`; docs/results.md, "What the voxel grid allows"), or "shift_mean": the same
# read on a grid twice as fine, from the heatmaps of the scene and of the scene shifted by half a
# voxel (two policy passes a step; `fine_heatmap`): on the shipped agent 44.5% against local_mean's
# 43.5%, push_buttons 24% -> 68% but turn_tap and close_jar down (docs/results.md). "shift_press"
# reads with shift_mean only where the gripper is closed on nothing before the action and stays
# closed after it (presses and pushes, the closed fingers the tool: there millimetres count and
# shift_mean won), with local_mean elsewhere (approaches, grasps and carries, where shift_mean
# lost); the second pass runs only on those steps. The shipped checkpoint reads with it: 49.0%
# (push_buttons 76%, slide_block 16% -> 8%).
# Here, not in agent.py, so that the command line checks a flag without importing torch.
READOUTS = ("argmax", "local_mean", "shift_mean", "shift_press")
SHIFTED_READOUTS = ("shift_mean", "shift_press")  # those that may read a second, shifted heatmap
LOCAL_MEAN_READOUTS = ("local_mean", "shift_press")  # those that read one heatmap with local_mean


def check_grasp_axis(value: float, name: str = "grasp_axis") -> float:
    """The grasp-axis prior's spread (model/agent.py, GRASP_AXIS_REACH): metres, finite, >= 0 (0: off).
    Here, like READOUTS, so that the command line checks it without importing torch."""
    if not 0 <= value < float("inf"):
        raise ValueError(f"{name} must be a finite spread >= 0 metres, got {value}")
    return float(value)


@dataclass(frozen=True)
class ModelConfig:
    # --- observation and voxels
    image_size: int = 128
    bounds: tuple[float, ...] = SCENE_BOUNDS
    voxel_size: int = 40  # voxels per side
    patch_size: int = 5  # 3D-conv patchify kernel and stride: (voxel_size / patch_size)^3 tokens
    voxel_feature_dim: int = 64  # after the 1x1x1 input conv (PerAct: 64)
    # --- Perceiver IO (bottom level)
    latents: int = 128
    latent_dim: int = 128
    cross_heads: int = 1
    self_attention_layers: int = 4
    heads: int = 4
    head_dim: int = 32
    dropout: float = 0.1
    film: bool = True  # condition voxel features on language and skill before patchifying (docs/architecture.md)
    # FiLM the full-resolution features the translation heatmap is read from, on the same
    # condition: the language then selects among the candidate targets right where they are scored.
    late_film: bool = False
    # How the FiLM condition summarises the instruction: "mean" of the projected language tokens
    # (every token weighs the same, so the one word that picks the target is diluted by the
    # rest), or "attention": learned queries attend over the tokens and can weigh that word most.
    # Worse held out on the small bench (docs/results.md, "An attention-pooled language condition").
    language_pool: str = "mean"
    # Token-level grounding: after the Perceiver decodes the voxel tokens, each attends to the
    # language tokens (residual), so every location can read the word that names it ("top",
    # "red") instead of one pooled summary for the whole scene. Worse held out on the small bench
    # (docs/results.md, "The decoded voxels reading the words"): off.
    decoder_language: bool = False
    # Word-to-voxel matching on the heatmap (CLIPort's dense language matching, here in 3D): each
    # full-resolution voxel's features are compared with every language token, and the soft
    # maximum over the tokens is added to the voxel's translation logit. A voxel can then score
    # high because it looks like the one word that names it ("red") rather than through a pooled
    # summary the whole scene shares. Its key projection starts at zero, so a warm start acts as before.
    # Worse: the shipped agent fine-tuned with it, 38.0% against 49.0% (docs/results.md, "The colour
    # word is a different feature in every phrasing"): off.
    language_match: bool = False
    language_match_dim: int = 32
    # The full-resolution conv over [upsampled, skip] features before the translation heatmap.
    # PerAct's is 3^3, half the cpu step (docs/benchmarks.md); at 1 the step is 1.55x faster but
    # learns less per step and no more per hour (docs/results.md), so 3 stays the default.
    final_conv_kernel: int = 3
    rotation_bins: int = 72  # per Euler axis: 5 degrees
    # Hover keyframes read from the point below them. The expert's approach is a pose in free space
    # straight above its grasp, its carry one straight above its place (sim/tasks/base.py: 7 to
    # 12 cm up), and those are the targets the heatmap misses even on its training demos, while it
    # finds the grasps and places themselves (docs/results.md). With heights here, a keyframe that
    # lies straight above the next by one of them is learned as that next keyframe's position
    # (the heatmap) plus a class "hover this high" (a head beside the gripper's); the agent acts
    # on the voxel raised by the predicted height. () = off (PerAct: every target in the heatmap).
    hover_heights: tuple[float, ...] = ()
    # Which way a hover lies from the keyframe below it: "up" (world z, straight above) or
    # "gripper" (back along the gripper's approach axis, its z, in the pose it holds there), so
    # open_drawer's approach 10 cm in front of the handle is a hover too; for the top-down grasps
    # and places of the other tasks both are the same. Under the SE(3) augmentation the axis turns
    # with the scene. Measured as the shipped agent's fine-tune: 40.5% against 43.5% for "up" (the
    # drawer's first action lands, its success barely moves; docs/results.md), so "up" stays.
    hover_axis: str = "up"
    # A sub-voxel offset head: 3 more channels on the heatmap's features give, at each voxel, where
    # in it (-0.5..0.5 voxel per axis) the target lies, so the action is the voxel centre plus
    # that offset. PerAct has none (its 1 cm voxels are fine enough); at cpu's 3.1 cm, the
    # scripted expert snapped to voxel centres succeeds in 72.5% of episodes (0% push_buttons,
    # 16% light_bulb_in; docs/results.md, "What the voxel grid allows").
    translation_offset: bool = False
    # --- language
    # Which frozen text encoder reads the instruction (TEXT_ENCODERS): "minilm" (all-MiniLM-L6-v2,
    # whose weights ship in a PyPI package), "clip" (the paper's ViT-B-32 tower; its weights must be
    # on disk) or "clip-random" (that tower seeded at random: its words carry no meaning).
    text_encoder: str = "minilm"
    language_tokens: int = 77
    # Standardise each token feature by its mean and spread over the training instructions (stats
    # kept with the weights). A randomly initialised text tower gives one task's instructions
    # nearly the same pooled features (cosine 0.977; 0.881 standardised: docs/results.md). On in `cpu`.
    language_norm: bool = False
    # Where CLIP's features are read (model/text.py): "tower", its last layer (the paper's), or
    # "embedding", its input (token + position embeddings), for when only a randomly initialised
    # tower exists and its transformer blurs the words together. No better in closed loop (23.0%
    # against 24.0% and 20.5% for two tower seeds at 6,000 steps; docs/results.md). "both": the two
    # side by side (1024 features a token), so that a tower-trained agent can be fine-tuned onto the
    # embedding's features starting exactly as it was (model/train.py `warm_start` widens its
    # language inputs with zeros). The shipped agent fine-tuned so for 3,000 steps: 46.0%, not
    # better (docs/results.md, thirty-second session). MiniLM has "tower" only (its last layer).
    text_features: str = "tower"
    # --- skill model (top level)
    skill_image_size: int = 64  # camera images are resized to this for the skill CNN
    skill_cnn_channels: tuple[int, ...] = (16, 32, 64)
    skill_dim: int = 128  # transformer width
    skill_heads: int = 4
    skill_history: int = 4  # history observations sampled within the current snippet
    max_timestep: int = 32  # positional embedding size for the keyframe timestep
    # The keyframe timestep as a learned embedding on every voxel token of the policy, beside
    # PerAct's one scalar in the proprioception (2 / 31 apart from one keyframe to the next). The
    # last in-between inputs of a lift (target: the lift, "stay") look like the keyframe that ends it
    # (target: the carry) and differ only in that scalar (docs/results.md, "The agent stays where it
    # is after a lift"). Zero at first, so a warm start acts as before.
    policy_timestep: bool = False
    codebook_size: int = 20
    codebook_dim: int = 16
    codebook_decay: float = 0.99
    commitment_weight: float = 0.25
    skill_embed_dim: int = 64  # the code's embedding as the policy sees it
    # --- ablation switches (the rows of Table 1)
    policy: str = "perceiver"  # or "image_bc": the plain image behaviour-cloning baseline (model/bc.py)
    use_language: bool = True  # language into the bottom level
    use_skill: bool = True  # the top level and its code into the bottom level

    @property
    def tokens_per_side(self) -> int:
        return self.voxel_size // self.patch_size

    @property
    def language_dim(self) -> int:
        """Features a language token has: the encoder's width, twice CLIP's for text_features="both"."""
        width = TEXT_ENCODERS.get(self.text_encoder, 0)
        return 2 * width if self.text_features == "both" else width

    def validate(self) -> None:
        if self.voxel_size % self.patch_size:
            raise ValueError(f"voxel_size {self.voxel_size} must be a multiple of patch_size {self.patch_size}")
        if len(self.bounds) != 6:
            raise ValueError("bounds must have 6 values (x0, y0, z0, x1, y1, z1)")
        if self.final_conv_kernel not in (1, 3, 5):
            raise ValueError(f"final_conv_kernel must be 1, 3 or 5, got {self.final_conv_kernel}")
        if any(not 0 < h <= 0.5 for h in self.hover_heights) or len(set(self.hover_heights)) != len(self.hover_heights):
            raise ValueError(f"hover_heights must be distinct heights in metres in (0, 0.5], got {self.hover_heights}")
        if self.hover_axis not in HOVER_AXES:
            raise ValueError(f"hover_axis must be one of {HOVER_AXES}, got {self.hover_axis!r}")
        if 360 % self.rotation_bins:
            raise ValueError("rotation_bins must divide 360")
        if self.language_pool not in LANGUAGE_POOLS:
            raise ValueError(f"unknown language_pool {self.language_pool!r}; choose from {LANGUAGE_POOLS}")
        if self.text_features not in TEXT_FEATURES:
            raise ValueError(f"unknown text_features {self.text_features!r}; choose from {TEXT_FEATURES}")
        if self.text_encoder not in TEXT_ENCODERS:
            raise ValueError(f"unknown text_encoder {self.text_encoder!r}; choose from {tuple(TEXT_ENCODERS)}")
        if self.text_encoder == "minilm" and self.text_features != "tower":
            raise ValueError(f"text_features={self.text_features!r} is CLIP's; MiniLM is read at its last layer "
                             "(text_features=tower)")
        if self.policy not in POLICIES:
            raise ValueError(f"unknown policy {self.policy!r}; choose from {POLICIES}")
        if self.policy == "image_bc" and self.use_skill:
            raise ValueError("the image_bc baseline has no skill level: set use_skill off")


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 3000
    batch_size: int = 4
    lr: float = 5e-4  # LAMB, as PerAct
    weight_decay: float = 1e-6
    warmup_steps: int = 100
    # after warm-up: "constant", or "cosine" down to lr * min_lr_ratio at the last step
    lr_schedule: str = "constant"
    min_lr_ratio: float = 0.05
    seed: int = 0
    multi_language: bool = True  # sample any phrasing of the variation (else the first template only)
    augment: bool = True  # PerAct's SE(3) augmentation
    # Batches of pairs: the same layout under two variations (demos from `collect --partners`),
    # one augmentation per pair, so the words are all that tells the two targets apart.
    paired_batches: bool = False
    # Translation target: 0 = the one voxel (PerAct); > 0 = a Gaussian of this many voxels around
    # it, so near misses are less wrong than far ones. `experact fit` always scores the one voxel.
    translation_sigma: float = 0.0
    # Fraction of the samples drawn from the decision transitions only (inputs at the start or at a
    # keyframe, what the agent acts from in closed loop); 0 = uniform over all, where demo
    # augmentation's in-between inputs outnumber them (model/dataset.py).
    decision_fraction: float = 0.0
    # Metres: demo augmentation's in-between inputs already this close to their target are dropped
    # (unless the snippet started there too); 0 = keep all (model/dataset.py, `transitions`).
    arrived_radius: float = 0.0
    # Probability that a sample's nameable colours are permuted, pixels and words alike (model/colors.py;
    # needs demos recorded with palette images; augmented samples only); 0 = never.
    color_swap: float = 0.0
    augment_translation: float = 0.125  # fraction of the bounds per axis
    augment_yaw_degrees: float = 45.0  # in rotation_bins steps
    checkpoint_every: int = 250
    log_every: int = 10
    num_workers: int = 0

    def __post_init__(self):
        if self.translation_sigma < 0:
            raise ValueError(f"translation_sigma must be >= 0, got {self.translation_sigma}")
        if not 0.0 <= self.decision_fraction <= 1.0:
            raise ValueError(f"decision_fraction must be in [0, 1], got {self.decision_fraction}")
        if not 0.0 <= self.color_swap <= 1.0:
            raise ValueError(f"color_swap must be in [0, 1], got {self.color_swap}")
        if self.arrived_radius < 0:
            raise ValueError(f"arrived_radius must be >= 0 (metres), got {self.arrived_radius}")
        if self.paired_batches and self.batch_size % 2:
            raise ValueError(f"paired_batches needs an even batch_size, got {self.batch_size}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"unknown lr_schedule {self.lr_schedule!r}; choose from {LR_SCHEDULES}")


@dataclass(frozen=True)
class Config:
    name: str
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "Config":
        def build(kind, values):
            if kind is ModelConfig:
                # language_dim follows from the encoder now; a config without text_encoder is from
                # before MiniLM, when CLIP's tower was the only encoder
                values = {"text_encoder": "clip", **{k: v for k, v in values.items() if k != "language_dim"}}
            known = {f.name for f in fields(kind)}
            unknown = set(values) - known
            if unknown:
                raise ValueError(f"unknown {kind.__name__} fields: {sorted(unknown)}")
            values = {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}
            return kind(**values)

        return cls(name=data["name"], model=build(ModelConfig, data.get("model", {})),
                   train=build(TrainConfig, data.get("train", {})))

    def with_ablation(self, ablation: str) -> "Config":
        model, train = self.model, self.train
        rows = {
            "obs_only": (dict(use_language=False, use_skill=False), dict(multi_language=False)),
            "obs_skill": (dict(use_language=False, use_skill=True), dict(multi_language=False)),
            "obs_lang": (dict(use_language=True, use_skill=False), dict(multi_language=False)),
            "single_lang": (dict(use_language=True, use_skill=True), dict(multi_language=False)),
            "multi_lang": (dict(use_language=True, use_skill=True), dict(multi_language=True)),
            # No SE(3) augmentation: it moves the points and targets, and the images would not follow.
            "image_bc": (dict(policy="image_bc", use_language=True, use_skill=False),
                         dict(multi_language=False, augment=False)),
        }
        if ablation not in rows:
            raise ValueError(f"unknown ablation {ablation!r}; choose from {sorted(rows)}")
        model_changes, train_changes = rows[ablation]
        return Config(f"{self.name}-{ablation}", replace(model, **model_changes), replace(train, **train_changes))


ABLATIONS = ("obs_only", "obs_skill", "obs_lang", "single_lang", "multi_lang", "image_bc")

CONFIGS: dict[str, Config] = {
    # Size chosen by step time on the 2-core machine (docs/benchmarks.md): 0.79 s per step at
    # batch 4, against 4.4 s for 40^3 with 64 voxel channels and 4 layers. Learning rate chosen by
    # measurement (docs/results.md, "Why the first agents underfit"): LAMB changes each layer by
    # about lr of its norm per step, so PerAct's 5e-4, made for 600k steps, barely moves a
    # few-thousand-step run; at 1e-3, 16 fixed samples were barely touched in 50 steps, at 1e-2 eight
    # were fitted in 75. language_norm: a lower held-out loss and more closed-loop successes than
    # without it for both seeds tried (docs/results.md, "Standardised language features").
    # late_film: held-out translation loss 4.47 against 5.31 on the same data and seed, and the
    # first agent whose first action follows the drawer word (docs/results.md, "The shipped agent: late FiLM").
    # 6,000 steps: twice the closed-loop success of 3,000 (24.0% against 12.0%, docs/results.md,
    # "Training longer"); about an hour on the 2-core machine at 2026-12-16's 0.57 s per step, two at
    # the 1.18 s of earlier sessions (docs/benchmarks.md). A Perceiver twice as wide and deep
    # (latent_dim=256, 4 layers) did worse in the same steps (17.5% against 24.0%; docs/results.md, "A wider, deeper
    # Perceiver").
    "cpu": Config(
        "cpu",
        ModelConfig(voxel_size=32, patch_size=4, voxel_feature_dim=32, self_attention_layers=2, language_norm=True,
                    late_film=True),
        TrainConfig(steps=6000, batch_size=4, lr=5e-3, warmup_steps=200, lr_schedule="cosine"),
    ),
    "paper": Config(
        "paper",
        ModelConfig(voxel_size=100, patch_size=5, latents=512, latent_dim=512, self_attention_layers=6, heads=8,
                    head_dim=64, skill_dim=512, skill_heads=8, skill_cnn_channels=(32, 64, 128)),
        TrainConfig(steps=600_000, batch_size=16),
    ),
    # A minute-scale model for tests and smoke runs.
    "tiny": Config(
        "tiny",
        ModelConfig(image_size=64, voxel_size=20, patch_size=5, voxel_feature_dim=16, latents=16, latent_dim=32,
                    self_attention_layers=1, heads=2, head_dim=16, skill_image_size=32, skill_cnn_channels=(8, 16), skill_dim=32,
                    skill_heads=2, codebook_size=8, codebook_dim=8, skill_embed_dim=16),
        TrainConfig(steps=50, batch_size=2, warmup_steps=5, checkpoint_every=25, log_every=5),
    ),
}


def get_config(spec: str) -> Config:
    """A named configuration, optionally with fields changed: "cpu" or "cpu:final_conv_kernel=1:lr=0.01".

    Any ModelConfig or TrainConfig field may be set, its value read as the field's type; the
    variant keeps the whole spec as its name, so runs, benchmarks and checkpoints say what they were.
    """
    name, *overrides = spec.split(":")
    if name not in CONFIGS:
        raise ValueError(f"unknown config {name!r}; known: {', '.join(CONFIGS)}")
    config = CONFIGS[name]
    if not overrides:
        return config
    changes: dict[str, dict] = {"model": {}, "train": {}}
    for item in overrides:
        key, sep, raw = item.partition("=")
        part = next((p for p, kind in (("model", ModelConfig), ("train", TrainConfig))
                     if key in {f.name for f in fields(kind)}), None)
        if not sep or part is None:
            raise ValueError(f"config change {item!r} must be FIELD=VALUE with a field of ModelConfig or TrainConfig")
        changes[part][key] = _parse_value(key, raw, getattr(getattr(config, part), key))
    model, train = replace(config.model, **changes["model"]), replace(config.train, **changes["train"])
    model.validate()
    return Config(spec, model, train)


def _parse_value(key: str, raw: str, current):
    try:
        if isinstance(current, bool):
            if raw.lower() not in ("true", "false", "1", "0"):
                raise ValueError
            return raw.lower() in ("true", "1")
        if isinstance(current, tuple):
            element = type(current[0]) if current else float  # the one empty default, hover_heights, holds floats
            return tuple(element(v) for v in raw.split("/")) if raw else ()  # "name=" clears it
        return type(current)(raw)
    except ValueError:
        kind = "a tuple (values separated by /)" if isinstance(current, tuple) else type(current).__name__
        raise ValueError(f"config change {key}={raw!r}: expected {kind}") from None
