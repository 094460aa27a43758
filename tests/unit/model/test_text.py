"""Text-encoder refusals that need no weights: a checkpoint read elsewhere in the encoder, CLIP without weights."""

import pytest


def test_a_checkpoint_read_at_another_place_of_the_encoder_is_refused(random_clip_tower):
    from model.text import TextEncoderMismatchError

    elsewhere = {**random_clip_tower.identity.to_dict(), "features": "embedding"}  # measured and left off
    with pytest.raises(TextEncoderMismatchError, match="'embedding' features, measured and left off"):
        random_clip_tower.check(elsewhere)
    random_clip_tower.check(
        {k: v for k, v in random_clip_tower.identity.to_dict().items() if k != "features"}
    )  # from before: the tower


def test_clip_without_its_weights_is_an_error_not_a_random_tower(monkeypatch, tmp_path):
    from model.text import ClipTextEncoder, TextEncoderWeightsError

    with pytest.raises(FileNotFoundError, match="not found"):
        ClipTextEncoder(weights="/nonexistent/clip.bin")
    monkeypatch.delenv("EXPERACT_CLIP_WEIGHTS", raising=False)
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path))  # an empty cache: no weights anywhere
    with pytest.raises(TextEncoderWeightsError, match="no CLIP weights"):
        ClipTextEncoder()
