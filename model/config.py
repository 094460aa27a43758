"""Every setting of the agent and its training: the fields, their checks, and how a checkpoint's
config is read back (settings removed or renamed since). The named configurations built from them
(`cpu`, `c2f-unet`, `paper`, ...) are in model/configs.py. The ablation rows of the paper's Table 1
are switches on one configuration (`use_language`, `use_skill`, `multi_language`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace

from sim.geometry import SCENE_BOUNDS

# The bottom levels (model/bottom.py's interface): PerAct's Perceiver over one voxel grid
# (model/policy.py), coarse-to-fine voxel grids (model/c2f.py), virtual orthographic views
# (model/views.py); and the plain image behaviour-cloning baseline of Table 1 (model/bc.py).
POLICIES = ("perceiver", "c2f", "views", "image_bc")
HOVER_POLICIES = ("perceiver", "c2f")  # the bottom levels with a hover head (ModelConfig.hover_heights)
SKILL_CONTEXTS = ("history", "snippet")  # ModelConfig.skill_context
POLICY_NAMES = {
    "perceiver": "Perceiver over one voxel grid",
    "c2f": "coarse-to-fine voxels",
    "views": "virtual views",
    "image_bc": "image behaviour cloning",
}  # as the pages name them
LR_SCHEDULES = ("constant", "cosine")
C2F_NETWORKS = ("perceiver", "unet")
# The text encoders (model/text.py) and their features a token: MiniLM is pretrained and installs
# with pip; CLIP needs its weights on disk; "clip-random" is CLIP's tower seeded at random (tests,
# comparisons, and the agents trained before MiniLM).
TEXT_ENCODERS = {"minilm": 384, "clip": 512, "clip-random": 512}
LANGUAGE_TOKENS = 77  # tokens an instruction is padded or cut to, for every encoder (CLIP's context)


@dataclass(frozen=True)
class ModelConfig:
    # --- observation and voxels
    image_size: int = 128
    bounds: tuple[float, ...] = SCENE_BOUNDS
    voxels_per_side: int = 40
    patch_size: int = 5  # 3D-conv patchify kernel and stride: (voxels_per_side / patch_size)^3 tokens
    voxel_feature_dim: int = 64  # after the 1x1x1 input conv (PerAct: 64)
    # --- Perceiver IO (bottom level)
    latents: int = 128
    latent_dim: int = 128
    cross_heads: int = 1
    self_attention_layers: int = 4
    heads: int = 4
    head_dim: int = 32
    dropout: float = 0.1
    film: bool = (
        True  # condition the features on language and skill before patchifying (docs/lab/language.md)
    )
    # FiLM the full-resolution features the translation heatmap is read from, on the same
    # condition: the language then selects among the candidate targets right where they are scored.
    late_film: bool = False
    # The full-resolution conv over [upsampled, skip] features before the translation heatmap.
    # PerAct's is 3^3, half the cpu step (docs/benchmarks.md); 1 is faster a step, no better an hour.
    final_conv_kernel: int = 3
    rotation_bins: int = 72  # per Euler axis: 5 degrees
    # Hover keyframes read from the point below them: a keyframe straight above the next by one of
    # these heights (the expert's approach above its grasp, its carry above its place) is learned as
    # that next keyframe's position (the heatmap) plus a class "hover this high" (a head beside the
    # gripper's); the agent acts on that position raised by the predicted height. () = off (PerAct).
    hover_heights: tuple[float, ...] = ()
    # --- coarse-to-fine voxels (policy "c2f", model/c2f.py): two grids of c2f_voxels^3, the coarse
    # over the bounds, the fine c2f_extent metres a side around the coarse choice (its cells are the
    # action resolution); in training the fine grid's focus is the target moved by up to
    # c2f_focus_noise coarse cells along each axis.
    c2f_voxels: int = 20
    c2f_patch: int = 4
    c2f_extent: float = 0.2
    c2f_focus_noise: float = 1.0
    # the network at the coarse and the fine level: "perceiver" (PerAct's, model/policy.py) or "unet"
    # (C2F-ARM's 3D U-Net, model/unet.py)
    c2f_networks: tuple[str, ...] = ("perceiver", "perceiver")
    # The weight of the named-voxel loss (model/named.py): a head tells which coarse voxels hold each
    # colour the words name, taught by the demos' palette images, and its probabilities are more
    # input channels of the coarse U-Net. 0 = off.
    named_voxels: float = 0.0
    # With named_voxels: each named word's voxels give a point, and every coarse voxel reads its
    # offsets from those points before the heatmap (model/keypoints.py RelativeFeatures).
    named_keypoints: bool = False
    # --- virtual views (policy "views", model/views.py): the points rendered orthographically onto
    # these faces of the bounds' cube, view_size pixels a side (the action resolution: the bounds'
    # side / view_size), read as patches of view_patch^2 pixels.
    view_size: int = 100
    view_patch: int = 10
    views: tuple[str, ...] = ("top", "front", "right")
    # --- language
    # Which frozen text encoder reads the instruction (TEXT_ENCODERS): "minilm" (all-MiniLM-L6-v2,
    # whose weights ship in a PyPI package), "clip" (the paper's ViT-B-32 tower; its weights must be
    # on disk) or "clip-random" (that tower seeded at random: its words carry no meaning).
    text_encoder: str = "minilm"
    # Standardise each token feature by its mean and spread over the training instructions (stats
    # kept with the weights). On in `cpu`.
    language_norm: bool = False
    # --- skill model (top level)
    skill_image_size: int = 64  # camera images are resized to this for the skill CNN
    skill_cnn_channels: tuple[int, ...] = (16, 32, 64)
    skill_dim: int = 128  # transformer width
    skill_heads: int = 4
    skill_history: int = 4  # history observations sampled within the current snippet
    max_timestep: int = 32  # positional embedding size for the keyframe timestep
    # Whether the top level reads the keyframe timestep (its embedding and proprio's entry). A clock
    # is the easiest thing for a code to follow, yet without it the codes collapse (docs/lab/skills.md);
    # without it the top level still sees its history. On: the paper's.
    skill_timestep: bool = True
    # What the top level's sequence holds: "history" (the decisions so far, then observations within
    # the current snippet) or "snippet" (the current snippet alone, its timesteps counted back from
    # the input and proprioception's time entry at 0: no absolute clock, as the authors' code).
    skill_context: str = "history"
    # Margin of the authors' repulsion, relu(margin - distance), between a sample's snippet and its
    # episode's other decision observations (each encoded alone, as negatives; training only), in
    # units of the median distance between codes (SkillModel.repulsion): what keeps clockless codes
    # from collapsing. 0 = off.
    skill_repulsion: float = 0.0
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
        return self.voxels_per_side // self.patch_size

    @property
    def hover_classes(self) -> int:
        """Classes of the hover head: "not at all" and each of `hover_heights`; 0 = no head."""
        return len(self.hover_heights) + 1 if self.hover_heights else 0

    @property
    def language_tokens(self) -> int:
        """Tokens an instruction is read as: the encoders' shared context length."""
        return LANGUAGE_TOKENS

    @property
    def language_dim(self) -> int:
        """Features a language token has: the encoder's width."""
        return TEXT_ENCODERS.get(self.text_encoder, 0)

    def validate(self) -> None:
        if self.voxels_per_side % self.patch_size:
            raise ValueError(
                f"voxels_per_side {self.voxels_per_side} must be a multiple of patch_size {self.patch_size}"
            )
        if len(self.bounds) != 6:
            raise ValueError("bounds must have 6 values (x0, y0, z0, x1, y1, z1)")
        if self.final_conv_kernel not in (1, 3, 5):
            raise ValueError(f"final_conv_kernel must be 1, 3 or 5, got {self.final_conv_kernel}")
        if any(not 0 < h <= 0.5 for h in self.hover_heights) or len(set(self.hover_heights)) != len(
            self.hover_heights
        ):
            raise ValueError(
                f"hover_heights must be distinct heights in metres in (0, 0.5], got {self.hover_heights}"
            )
        if 360 % self.rotation_bins:
            raise ValueError("rotation_bins must divide 360")
        if self.text_encoder not in TEXT_ENCODERS:
            raise ValueError(
                f"unknown text_encoder {self.text_encoder!r}; choose from {tuple(TEXT_ENCODERS)}"
            )
        if self.policy not in POLICIES:
            raise ValueError(f"unknown policy {self.policy!r}; choose from {POLICIES}")
        if self.skill_context not in SKILL_CONTEXTS:
            raise ValueError(f"unknown skill_context {self.skill_context!r}; choose from {SKILL_CONTEXTS}")
        if self.skill_repulsion < 0:
            raise ValueError(f"skill_repulsion is a margin, >= 0 (0 = off), got {self.skill_repulsion}")
        if self.policy == "image_bc" and self.use_skill:
            raise ValueError("the image_bc baseline has no skill level: set use_skill off")
        if self.hover_heights and self.policy not in HOVER_POLICIES:
            raise ValueError(
                f"hover_heights is a head of the {' and '.join(HOVER_POLICIES)} bottom levels, not of {self.policy!r}"
            )
        if self.named_voxels < 0:
            raise ValueError(f"named_voxels is a loss weight, >= 0 (0 = off), got {self.named_voxels}")
        if self.named_voxels and (
            self.policy != "c2f" or self.c2f_networks[0] != "unet" or not self.use_language
        ):
            raise ValueError(
                "named_voxels feeds the coarse U-Net of the c2f bottom level from the words: it needs "
                "policy c2f, c2f_networks starting with unet, and use_language"
            )
        if self.named_keypoints and not self.named_voxels:
            raise ValueError("named_keypoints are the points of the named voxels: it needs named_voxels > 0")
        if self.c2f_voxels % self.c2f_patch:
            raise ValueError(f"c2f_voxels {self.c2f_voxels} must be a multiple of c2f_patch {self.c2f_patch}")
        if not 0 < self.c2f_extent <= 1.0 or not 0 <= self.c2f_focus_noise:
            raise ValueError(
                f"c2f_extent must be in (0, 1] metres and c2f_focus_noise >= 0, got "
                f"{self.c2f_extent}, {self.c2f_focus_noise}"
            )
        if len(self.c2f_networks) != 2 or set(self.c2f_networks) - set(C2F_NETWORKS):
            raise ValueError(
                f"c2f_networks must name the coarse and the fine level's network, each one of "
                f"{C2F_NETWORKS}, got {self.c2f_networks}"
            )
        if self.policy == "c2f":  # the fine grid must hold the target wherever the noisy focus puts it
            coarse = (
                max(high - low for low, high in zip(self.bounds[:3], self.bounds[3:])) / self.c2f_voxels
            )  # the widest axis
            if self.c2f_focus_noise * coarse >= self.c2f_extent / 2:
                raise ValueError(
                    f"c2f_focus_noise {self.c2f_focus_noise} coarse cells ({self.c2f_focus_noise * coarse:.3f} m) "
                    f"must stay inside half the fine grid's extent ({self.c2f_extent / 2:.3f} m)"
                )
        if self.view_size % self.view_patch:
            raise ValueError(f"view_size {self.view_size} must be a multiple of view_patch {self.view_patch}")
        from model.views import VIEWS  # the views' geometry is theirs; names are checked here, at the edge

        if not self.views or len(set(self.views)) != len(self.views) or set(self.views) - set(VIEWS):
            raise ValueError(f"views must be distinct names from {tuple(VIEWS)}, got {self.views}")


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
    # Fraction of the samples drawn from the decision transitions only (inputs at the start or at a
    # keyframe, what the agent acts from in closed loop); 0 = uniform over all, where demo
    # augmentation's in-between inputs outnumber them (model/dataset.py).
    decision_fraction: float = 0.0
    # Probability that a sample's nameable colours are permuted, pixels and words alike (model/colors.py;
    # needs demos recorded with palette images; augmented samples only); 0 = never. The grounding
    # bench's direct level reaches its bar with it (docs/lab/grounding.md).
    color_swap: float = 0.0
    augment_translation: float = 0.125  # fraction of the bounds per axis
    augment_yaw_degrees: float = 45.0  # in rotation_bins steps
    checkpoint_every: int = 250
    log_every: int = 10

    def __post_init__(self):
        if not 0.0 <= self.decision_fraction <= 1.0:
            raise ValueError(f"decision_fraction must be in [0, 1], got {self.decision_fraction}")
        if not 0.0 <= self.color_swap <= 1.0:
            raise ValueError(f"color_swap must be in [0, 1], got {self.color_swap}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"unknown lr_schedule {self.lr_schedule!r}; choose from {LR_SCHEDULES}")


# Settings measured and left off (docs/lab/), with the value that meant "off" and the git tag whose
# code still reads them: a checkpoint's config holding the "off" value loads as before; one that used
# the setting needs the code at its tag.
PRUNED_AT = "lab/before-prune-48 (commit d68176b)"
PRUNED_AT_50 = "lab/before-prune-50 (commit d65fdac)"
HOVER_ABOVE_PREVIOUS_AT = "lab/hover-above-previous (commit 5f53f70)"
UNET_BOTTLENECK_LAYERS_AT = "lab/unet-bottleneck-layers (commit 0e7fa83)"
C2F_COARSE_FEATURES_AT = "lab/c2f-coarse-features (commit fdef55e)"
C2F_TARGET_SIGMA_AT = "lab/c2f-target-sigma (commit d035993)"
UNET_KEYPOINTS_AT = "lab/unet-keypoints (commit b9d1cbf)"
REMOVED = {
    "ModelConfig": {
        **{
            name: (off, PRUNED_AT)
            for name, off in {
                "language_pool": "mean",
                "decoder_language": False,
                "language_match": False,
                "language_match_dim": 32,
                "hover_axis": "up",
                "translation_offset": False,
                "text_features": "tower",
                "policy_timestep": False,
            }.items()
        },
        "skill_timestep_dropout": (0.0, PRUNED_AT_50),
        "language_tokens": (77, PRUNED_AT_50),
        "hover_above_previous": (False, HOVER_ABOVE_PREVIOUS_AT),
        "unet_bottleneck_layers": (1, UNET_BOTTLENECK_LAYERS_AT),
        "c2f_coarse_features": (False, C2F_COARSE_FEATURES_AT),
        "c2f_target_sigma": (0.0, C2F_TARGET_SIGMA_AT),
        "unet_keypoints": (0, UNET_KEYPOINTS_AT),
    },
    "TrainConfig": {
        name: (off, PRUNED_AT)
        for name, off in {
            "paired_batches": False,
            "translation_sigma": 0.0,
            "arrived_radius": 0.0,
            "num_workers": 0,
        }.items()
    },
}
# Fields renamed, old name -> new: a checkpoint's config under the old name loads as the new.
RENAMED = {"ModelConfig": {"voxel_size": "voxels_per_side"}, "TrainConfig": {}}


@dataclass(frozen=True)
class Config:
    name: str
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> Config:
        def build(kind, values):
            if kind is ModelConfig:
                # language_dim follows from the encoder now; a config without text_encoder is from
                # before MiniLM, when CLIP's tower was the only encoder
                values = {"text_encoder": "clip", **{k: v for k, v in values.items() if k != "language_dim"}}
            values = {RENAMED[kind.__name__].get(k, k): v for k, v in values.items()}
            known = {f.name for f in fields(kind)}
            for name, (off, tag) in REMOVED[kind.__name__].items():  # measured and left off, at its "off"
                if name in values and values.pop(name) != off:
                    raise ValueError(
                        f"this config sets {name}, measured and left off; the code that reads it is "
                        f"at the git tag {tag}"
                    )
            unknown = set(values) - known
            if unknown:
                raise ValueError(f"unknown {kind.__name__} fields: {sorted(unknown)}")
            values = {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}
            return kind(**values)

        return cls(
            name=data["name"],
            model=build(ModelConfig, data.get("model", {})),
            train=build(TrainConfig, data.get("train", {})),
        )

    def with_ablation(self, ablation: str) -> Config:
        model, train = self.model, self.train
        rows = {
            "obs_only": (dict(use_language=False, use_skill=False), dict(multi_language=False)),
            "obs_skill": (dict(use_language=False, use_skill=True), dict(multi_language=False)),
            "obs_lang": (dict(use_language=True, use_skill=False), dict(multi_language=False)),
            # PerAct itself: the words only as tokens beside the voxels' in the Perceiver (late
            # fusion), no FiLM; obs_lang is the same network with this configuration's FiLM.
            "peract": (
                dict(use_language=True, use_skill=False, film=False, late_film=False),
                dict(multi_language=False),
            ),
            "single_lang": (dict(use_language=True, use_skill=True), dict(multi_language=False)),
            "multi_lang": (dict(use_language=True, use_skill=True), dict(multi_language=True)),
            # No SE(3) augmentation: it moves the points and targets, and the images would not follow.
            "image_bc": (
                dict(policy="image_bc", use_language=True, use_skill=False),
                dict(multi_language=False, augment=False),
            ),
        }
        if ablation not in rows:
            raise ValueError(f"unknown ablation {ablation!r}; choose from {sorted(rows)}")
        model_changes, train_changes = rows[ablation]
        return Config(
            f"{self.name}-{ablation}", replace(model, **model_changes), replace(train, **train_changes)
        )


ABLATIONS = ("obs_only", "obs_skill", "obs_lang", "peract", "single_lang", "multi_lang", "image_bc")
