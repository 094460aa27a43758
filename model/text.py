"""The language encoder: open_clip's ViT-B-32 text tower, per-token features (77 x 512), frozen.

`features` picks where the features are read: "tower" (the paper's: the tower's last layer) or
"embedding" (its input: token + position embeddings, the transformer skipped). The second is for
when no pretrained weights exist: a randomly initialised transformer mixes the tokens together,
so the one word that picks the target ("top" against "bottom") has standardised cosine 0.60
between the two instructions after it, 0.17 before it (docs/results.md, "Reading the words
before the random tower"; in closed loop no better than the tower so far); with pretrained
weights the tower is what the paper uses.

Weights come from, in order: an explicit file (argument or $EXPERACT_CLIP_WEIGHTS), the local
Hugging Face cache (open_clip's `openai` tag), or, failing both, a seeded random
initialisation with a loud warning. Nothing is ever downloaded. The identity (which source,
plus a fingerprint of a probe embedding) goes into every checkpoint, so a model trained on one
encoder is never silently run on another.
"""

from __future__ import annotations

import hashlib
import logging
import os
import warnings
from dataclasses import asdict, dataclass

import torch

from model.config import TEXT_FEATURES as FEATURES

MODEL_NAME = "ViT-B-32"
PRETRAINED_TAG = "openai"
CONTEXT_LENGTH = 77
WIDTH = 512
WEIGHTS_ENV = "EXPERACT_CLIP_WEIGHTS"
PROBE = "pick up the red block and put it in the top drawer"
HF_FILES = ("open_clip_model.safetensors", "open_clip_pytorch_model.bin")

log = logging.getLogger(__name__)


class TextEncoderMismatchError(RuntimeError):
    """A checkpoint was trained with a different text encoder than the one loaded now."""


@dataclass(frozen=True)
class TextEncoderIdentity:
    name: str
    source: str  # "file:<path>", "hf-cache:<tag>" or "random:seed=<n>"
    fingerprint: str
    features: str = "tower"  # checkpoints from before 2026-12-16 hold no such key: they used the tower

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
        self.identity = TextEncoderIdentity(MODEL_NAME, source, self._fingerprint(), features)

    def _fingerprint(self) -> str:
        tokens, _ = self._encode([PROBE])
        rounded = torch.round(tokens[0, :8] * 1e3).to(torch.int64)  # robust to float noise across machines
        return hashlib.sha256(rounded.numpy().tobytes()).hexdigest()[:16]

    @torch.no_grad()
    def _encode(self, texts: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        model = self.model
        ids = self.tokenizer(texts)
        x = model.token_embedding(ids) + model.positional_embedding
        if self.features == "tower":
            x = model.transformer(x, attn_mask=model.attn_mask)
            x = model.ln_final(x)
        eot = ids.argmax(dim=-1)  # the end-of-text token has the largest id
        mask = torch.arange(CONTEXT_LENGTH)[None, :] <= eot[:, None]
        return x.float(), mask

    def encode(self, texts: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-token features (B, 77, 512) and a mask (B, 77) of the real tokens (start..end)."""
        for text in texts:
            if not isinstance(text, str) or not text.strip():
                raise ValueError("an instruction must be a non-empty string")
        missing = [t for t in dict.fromkeys(texts) if t not in self._cache]
        if missing:
            tokens, mask = self._encode(missing)
            for i, text in enumerate(missing):
                self._cache[text] = (tokens[i], mask[i])
        return (torch.stack([self._cache[t][0] for t in texts]), torch.stack([self._cache[t][1] for t in texts]))

    def check(self, expected: dict) -> None:
        """Raise unless this encoder is the one a checkpoint was trained with."""
        trained_features = expected.get("features", "tower")
        if trained_features != self.features:
            raise TextEncoderMismatchError(
                f"the checkpoint was trained on the text encoder's {trained_features!r} features, but the one "
                f"loaded now gives {self.features!r} features (ModelConfig.text_features)")
        if expected.get("fingerprint") != self.identity.fingerprint or expected.get("name") != self.identity.name:
            raise TextEncoderMismatchError(
                f"the checkpoint was trained with text encoder {expected.get('name')} from "
                f"{expected.get('source')} (fingerprint {expected.get('fingerprint')}), but the one loaded now is "
                f"{self.identity.name} from {self.identity.source} (fingerprint {self.identity.fingerprint}). "
                f"Point ${WEIGHTS_ENV} at the weights used in training.")
