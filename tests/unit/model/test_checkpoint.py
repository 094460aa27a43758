"""Checkpoint files (model/checkpoint.py): a damaged one is a clear error."""

import pytest

from model.checkpoint import CheckpointError, load_checkpoint


def test_damaged_checkpoint_is_a_clear_error(tmp_path):
    path = tmp_path / "broken.pt"
    path.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="broken.pt"):
        load_checkpoint(path)
