"""The language encoder: open_clip's ViT-B-32 text tower, per-token features (77 x 512), frozen.

`features` picks where the features are read: "tower" (the paper's: the tower's last layer),
"embedding" (its input: token + position embeddings, the transformer skipped), or "both" side by
side (77 x 1024: tower first, so a tower-trained agent can be widened onto both). The second is for
when no pretrained weights exist: a randomly initialised transformer mixes the tokens together,
so the one word that picks the target ("top" against "bottom") has standardised cosine 0.60
between the two instructions after it, 0.17 before it (docs/results.md, "Reading the words
before the random tower"; in closed loop no better than the tower so far); with pretrained
weights the tower is what the paper uses.

Weights come from, in order: an explicit file (argument or $EXPERACT_CLIP_WEIGHTS), the local
Hugging Face cache (open_clip's `openai` tag), or, failing both, a seeded random
initialisation with a loud warning. Nothing is ever downloaded. The identity (which source,
plus a probe embedding and its fingerprint) goes into every checkpoint, so a model trained on
one encoder is never silently run on another. The check compares the probe's values within a
tolerance, not the fingerprint: the same weights on another CPU give features a few 1e-7 apart
(other matmul kernels), and that is enough to flip a rounded value and so the hash (seen
2026-12-17: 3 of the 4,096 rounded values, on a machine with AVX2 where training had AVX-512).
"""

from __future__ import annotations

import hashlib
import itertools
import logging
import os
import warnings
from dataclasses import asdict, dataclass, field

import torch

from model.config import TEXT_FEATURES as FEATURES

MODEL_NAME = "ViT-B-32"
PRETRAINED_TAG = "openai"
CONTEXT_LENGTH = 77
WIDTH = 512
WEIGHTS_ENV = "EXPERACT_CLIP_WEIGHTS"
PROBE = "pick up the red block and put it in the top drawer"
HF_FILES = ("open_clip_model.safetensors", "open_clip_pytorch_model.bin")
# Two encoders are the same if their probe features agree within this: float noise across CPUs
# is ~1e-6, another seed or other weights differ by ~1e-2 (embedding features) to ~1 (tower).
PROBE_TOLERANCE = 1e-3
PROBE_SHAPE = (8, 8)  # the probe values kept: the first 8 tokens' first 8 channels

log = logging.getLogger(__name__)


class TextEncoderMismatchError(RuntimeError):
    """A checkpoint was trained with a different text encoder than the one loaded now."""


@dataclass(frozen=True)
class TextEncoderIdentity:
    name: str
    source: str  # "file:<path>", "hf-cache:<tag>" or "random:seed=<n>"
    fingerprint: str  # names the encoder (a hash of the rounded probe features)
    features: str = "tower"  # checkpoints from before 2026-12-16 hold no such key: they used the tower
    # The probe features themselves (PROBE_SHAPE, row-major), compared within PROBE_TOLERANCE;
    # checkpoints from before 2026-12-17 hold only the fingerprint.
    probe: tuple[float, ...] = field(default=())

    @property
    def pretrained(self) -> bool:
        return not self.source.startswith("random:")

    def to_dict(self) -> dict:
        return asdict(self)


def _cached_pretrained_file() -> str | None:
    """The `openai` weights if the Hugging Face cache already holds them (no network)."""
    import open_clip.pretrained as pretrained

    try:
        from huggingface_hub import try_to_load_from_cache
    except ImportError:  # pragma: no cover - open_clip depends on huggingface_hub
        return None
    config = pretrained.get_pretrained_cfg(MODEL_NAME, PRETRAINED_TAG)
    repo = config.get("hf_hub", "").strip("/")
    for filename in HF_FILES:
        path = try_to_load_from_cache(repo, filename) if repo else None
        if isinstance(path, str) and os.path.isfile(path):
            return path
    return None


class TextEncoder:
    """Frozen CLIP text tower with a cache of embeddings per instruction string."""

    def __init__(self, weights: str | None = None, seed: int = 0, allow_random: bool = True,
                 features: str = "tower"):
        import open_clip

        if features not in FEATURES:
            raise ValueError(f"unknown text features {features!r}; choose from {FEATURES}")
        self.features = features

        weights = weights or os.environ.get(WEIGHTS_ENV) or None
        if weights is not None and not os.path.isfile(weights):
            raise FileNotFoundError(f"CLIP text weights not found: {weights}")
        path = weights or _cached_pretrained_file()
        if path is not None:
            model = open_clip.create_model(MODEL_NAME, pretrained=path, weights_only=True)
            source = f"file:{path}" if weights else f"hf-cache:{PRETRAINED_TAG}"
        else:
            if not allow_random:
                raise FileNotFoundError(
                    f"no CLIP weights: set ${WEIGHTS_ENV} or put open_clip's {MODEL_NAME}/{PRETRAINED_TAG} "
                    "weights in the Hugging Face cache")
            message = (f"CLIP {MODEL_NAME} weights not found (${WEIGHTS_ENV} unset, none cached): using a "
                       f"RANDOMLY INITIALISED text tower (seed {seed}). Language features carry no "
                       "pretrained meaning; models trained with it work only with this same encoder.")
            warnings.warn(message, stacklevel=2)
            log.warning(message)
            state = torch.random.get_rng_state()
            torch.manual_seed(seed)
            model = open_clip.create_model(MODEL_NAME, pretrained=None)
            torch.random.set_rng_state(state)
            source = f"random:seed={seed}"
        del model.visual  # only the text tower is used
        self.model = model.eval().requires_grad_(False)
        self.tokenizer = open_clip.get_tokenizer(MODEL_NAME)
        self._cache: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}
        tokens, _ = self._encode([PROBE])
        self._probe_tokens = tokens[0, :8]
        rows, cols = PROBE_SHAPE
        probe = tuple(round(float(v), 6) for v in self._probe_tokens[:rows, :cols].flatten())
        self.identity = TextEncoderIdentity(MODEL_NAME, source, _fingerprint(self._probe_tokens), features, probe)

    @torch.no_grad()
    def _encode(self, texts: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        model = self.model
        ids = self.tokenizer(texts)
        embedded = model.token_embedding(ids) + model.positional_embedding
        x = embedded
        if self.features in ("tower", "both"):
            x = model.ln_final(model.transformer(embedded, attn_mask=model.attn_mask))
        if self.features == "both":
            x = torch.cat([x, embedded], dim=-1)
        eot = ids.argmax(dim=-1)  # the end-of-text token has the largest id
        mask = torch.arange(CONTEXT_LENGTH)[None, :] <= eot[:, None]
        return x.float(), mask

    def encode(self, texts: list[str], cache: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-token features (B, 77, 512; 1024 for "both") and a mask (B, 77) of the real tokens (start..end).
        `cache=False` still reads the cache but does not add to it (colour-swapped phrasings)."""
        for text in texts:
            if not isinstance(text, str) or not text.strip():
                raise ValueError("an instruction must be a non-empty string")
        missing = [t for t in dict.fromkeys(texts) if t not in self._cache]
        fresh: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}
        if missing:
            tokens, mask = self._encode(missing)
            fresh = {text: (tokens[i], mask[i]) for i, text in enumerate(missing)}
            if cache:
                self._cache.update(fresh)
        rows = [fresh[t] if t in fresh else self._cache[t] for t in texts]
        return torch.stack([r[0] for r in rows]), torch.stack([r[1] for r in rows])

    def check(self, expected: dict, other_features: bool = False) -> None:
        """Raise unless this encoder is the one a checkpoint was trained with. `other_features`
        (a fine-tune that reads it at another place) also accepts the same encoder's other
        features; their probes differ, so then only its name and source are compared."""
        trained_features = expected.get("features", "tower")
        if trained_features != self.features and other_features:
            if (expected.get("name"), expected.get("source")) != (self.identity.name, self.identity.source):
                raise TextEncoderMismatchError(
                    f"the checkpoint was trained with text encoder {expected.get('name')} from "
                    f"{expected.get('source')}, this one is {self.identity.name} from {self.identity.source}: "
                    "only the place features are read from (text_features) may change")
            return
        if trained_features != self.features:
            raise TextEncoderMismatchError(
                f"the checkpoint was trained on the text encoder's {trained_features!r} features, but the one "
                f"loaded now gives {self.features!r} features (ModelConfig.text_features)")
        if expected.get("name") != self.identity.name or not self._same_probe(expected):
            raise TextEncoderMismatchError(
                f"the checkpoint was trained with text encoder {expected.get('name')} from "
                f"{expected.get('source')} (fingerprint {expected.get('fingerprint')}), but the one loaded now is "
                f"{self.identity.name} from {self.identity.source} (fingerprint {self.identity.fingerprint}). "
                f"Point ${WEIGHTS_ENV} at the weights used in training.")

    def _same_probe(self, expected: dict) -> bool:
        if expected.get("probe"):
            theirs = torch.tensor(expected["probe"], dtype=torch.float32)
            ours = torch.tensor(self.identity.probe, dtype=torch.float32)
            return theirs.shape == ours.shape and bool((theirs - ours).abs().max() <= PROBE_TOLERANCE)
        # an older checkpoint keeps only the hash: allow the roundings float noise could have flipped
        return _fingerprint_within_noise(self._probe_tokens, expected.get("fingerprint"))


def _fingerprint(probe_tokens: torch.Tensor) -> str:
    return _hash_rounded(torch.round(probe_tokens * 1e3).to(torch.int64))


def _hash_rounded(rounded: torch.Tensor) -> str:
    """The fingerprint of the probe features rounded to 1e-3 (int64, the probe tokens' shape)."""
    return hashlib.sha256(rounded.numpy().tobytes()).hexdigest()[:16]


def _fingerprint_within_noise(probe_tokens: torch.Tensor, fingerprint: str | None, noise: float = 1e-5,
                              most: int = 12) -> bool:
    """Whether `fingerprint` is the hash of these probe features with some of the values that lie
    within `noise` of a rounding boundary rounded the other way (at most `most` such values tried)."""
    scaled = (probe_tokens.double() * 1e3).flatten()
    rounded = torch.round(scaled).to(torch.int64)
    margin = (scaled - scaled.floor() - 0.5).abs()  # 0: on a boundary
    near = torch.nonzero(margin < noise * 1e3).flatten()
    near = near[margin[near].argsort()][:most]
    other = torch.where(rounded[near] > scaled[near], rounded[near] - 1, rounded[near] + 1)
    shape = probe_tokens.shape
    for flips in itertools.product((False, True), repeat=len(near)):
        flipped = torch.tensor(flips, dtype=torch.bool)
        candidate = rounded.clone()
        candidate[near[flipped]] = other[flipped]
        if _hash_rounded(candidate.reshape(shape)) == fingerprint:
            return True
    return False
