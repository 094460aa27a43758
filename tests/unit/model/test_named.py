"""Named voxels (model/named.py): the points showing a colour the words name, as a voxel target and
a channel the coarse U-Net reads."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from model.named import named_pixels, named_voxel_targets
from tests.support.policy_inputs import DESIGNS, make_inputs, make_policy, make_targets

NAMES = ["red", "blue", "green"]


def test_a_pixel_is_named_when_its_colour_as_shown_is_in_the_words():
    palette = np.array([[0, 1, 2, 3]])  # none, red, blue, green
    assert named_pixels(palette, NAMES, "push the red block toward the green target").tolist() == [
        [0, 1, 0, 1]
    ]
    # under a swap the words name the colours shown: red is painted blue, blue red
    swapped = named_pixels(palette, NAMES, "push the blue block", {"red": "blue", "blue": "red"})
    assert swapped.tolist() == [[0, 1, 0, 0]]
    assert not named_pixels(palette, NAMES, "push the reddish block").any()  # whole words only


def test_a_voxel_is_named_when_most_of_its_points_are():
    bounds, size = (0.0, 0.0, 0.0, 1.0, 1.0, 1.0), 4
    points = torch.tensor([[[0.1, 0.1, 0.1], [0.12, 0.1, 0.1], [0.15, 0.1, 0.1], [0.9, 0.9, 0.9]]])
    named = torch.tensor([[1.0, 1.0, 0.0, 0.0]])
    grid = named_voxel_targets(points, named, bounds, size)
    assert grid.shape == (1, 4, 4, 4) and grid[0, 0, 0, 0] == 1 and grid.sum() == 1


@pytest.mark.parametrize("keypoints", [0, 2])  # with keypoints, the named voxels are their prior
def test_the_coarse_u_net_reads_the_named_channel_and_its_loss_reaches_the_head(keypoints):
    cfg = replace(DESIGNS["c2f-unet"], named_voxels=0.5, unet_keypoints=keypoints)
    policy = make_policy(cfg)
    inputs, targets = make_inputs(cfg), make_targets(cfg)
    named = torch.zeros(2, inputs["points"].shape[1])
    named[:, -100:] = 1.0  # some points of a blob
    targets["named"] = named_voxel_targets(inputs["points"], named, cfg.bounds, cfg.c2f_voxels)
    targets["named_known"] = torch.tensor([True, False])  # the second demo has no palette images
    outputs = policy(**inputs, focus=targets["position"])
    assert outputs["coarse_named"].shape == (2, *(cfg.c2f_voxels,) * 3)
    result, _ = policy.loss(outputs, targets)
    assert torch.isfinite(result["named_voxels"]) and result["named_voxels"] > 0
    result["named_voxels"].backward()
    assert policy.named.film.weight.grad.abs().sum() > 0


def test_named_voxels_needs_the_coarse_u_net_and_the_words():
    with pytest.raises(ValueError, match="named_voxels"):
        replace(DESIGNS["c2f"], named_voxels=1.0).validate()
    with pytest.raises(ValueError, match="named_voxels"):
        replace(DESIGNS["c2f-unet"], named_voxels=1.0, use_language=False).validate()
    with pytest.raises(ValueError, match="named_voxels"):
        replace(DESIGNS["c2f-unet"], named_voxels=-1.0).validate()
