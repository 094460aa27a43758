"""Named voxels (model/named.py): the points showing a colour the words name, as a voxel target and
a channel the coarse U-Net reads."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from model.named import (
    NAMED_WORDS,
    named_channels,
    named_distribution,
    named_keypoints,
    named_pixels,
    named_point_error,
    named_voxel_loss,
    named_voxel_targets,
)
from model.voxel import Voxelizer
from tests.support.policy_inputs import DESIGNS, make_inputs, make_policy, make_targets

NAMES = ["red", "blue", "green"]


def test_each_colour_word_has_its_channel_in_the_order_the_words_say_them():
    palette = np.array([[0, 1, 2, 3]])  # none, red, blue, green
    named = named_pixels(palette, NAMES, "push the green block toward the red target")
    assert named.shape == (1, 4, NAMED_WORDS)
    assert named[0, :, 0].tolist() == [0, 0, 0, 1]  # green, said first
    assert named[0, :, 1].tolist() == [0, 1, 0, 0]  # then red
    assert not named[..., 2].any()
    # under a swap the words name the colours shown: red is painted blue, blue red
    swapped = named_pixels(palette, NAMES, "push the blue block", {"red": "blue", "blue": "red"})
    assert swapped[0, :, 0].tolist() == [0, 1, 0, 0]
    assert not named_pixels(palette, NAMES, "push the reddish block").any()  # whole words only


def test_a_voxel_holds_a_words_colour_when_most_of_its_points_show_it():
    bounds, size = (0.0, 0.0, 0.0, 1.0, 1.0, 1.0), 4
    points = torch.tensor([[[0.1, 0.1, 0.1], [0.12, 0.1, 0.1], [0.15, 0.1, 0.1], [0.9, 0.9, 0.9]]])
    named = torch.zeros(1, 4, NAMED_WORDS)
    named[0, :2, 0] = 1.0  # two of the first voxel's three points show the first word's colour
    named[0, 3, 1] = 1.0  # the far point the second's
    grid = named_voxel_targets(points, named, bounds, size)
    assert grid.shape == (1, NAMED_WORDS, 4, 4, 4)
    assert grid[0, 0, 0, 0, 0] == 1 and grid[0, 1, 3, 3, 3] == 1 and grid.sum() == 2


def test_a_words_point_is_where_its_voxels_are_and_absent_when_not_said():
    voxels = Voxelizer((0.0, 0.0, 0.0, 1.0, 1.0, 1.0), 8)(
        torch.tensor([[[0.1, 0.1, 0.1], [0.9, 0.8, 0.7]]]), torch.rand(1, 2, 3)
    )
    logits = torch.zeros((1, NAMED_WORDS, 8, 8, 8))
    logits[0, 0, 7, 6, 5] = 30.0  # the first word: the second point's voxel
    logits[0, 1, 0, 0, 0] = 30.0  # the second word: the first point's
    presence = torch.tensor([[5.0, 5.0, -5.0]])
    distribution = named_distribution(logits, voxels)
    points, present = named_keypoints(distribution, presence, voxels)
    assert torch.allclose(points[0, 0], torch.tensor([7, 6, 5]) / 8, atol=1e-4)
    assert torch.allclose(points[0, 1], torch.zeros(3), atol=1e-4)
    assert present.tolist() == [[1.0, 1.0, 0.0]]
    channels = named_channels(distribution, presence)
    assert channels[0, 0, 7, 6, 5] > 0.99 and channels[0, 0, 0, 0, 0] < 1e-6
    assert channels[0, 2].max() < 0.01  # an unsaid word's channel is dark


def test_a_words_point_is_the_mean_of_its_distribution_over_the_occupied_voxels_only():
    voxels = Voxelizer((0.0, 0.0, 0.0, 1.0, 1.0, 1.0), 8)(
        torch.tensor([[[0.1, 0.1, 0.1], [0.9, 0.1, 0.1]]]), torch.rand(1, 2, 3)
    )
    logits = torch.zeros((1, NAMED_WORDS, 8, 8, 8))  # uniform: 510 empty voxels must not count
    points, _ = named_keypoints(named_distribution(logits, voxels), torch.ones(1, NAMED_WORDS), voxels)
    assert torch.allclose(points[0, 0], torch.tensor([3.5, 0, 0]) / 8, atol=1e-4)


@pytest.mark.parametrize("points", [False, True])  # with named_keypoints, each word's point too
def test_the_coarse_u_net_reads_the_named_channels_and_only_their_loss_teaches_the_head(points):
    cfg = replace(DESIGNS["c2f-unet"], named_voxels=0.5, named_keypoints=points)
    policy = make_policy(cfg)
    inputs, targets = make_inputs(cfg), make_targets(cfg)
    named = torch.zeros(2, inputs["points"].shape[1], NAMED_WORDS)
    x = inputs["points"][..., 0]
    named[..., 0] = (x < x.median()).float()  # the first word's colour painted on one side
    targets["named"] = named_voxel_targets(inputs["points"], named, cfg.bounds, cfg.c2f_voxels)
    targets["named_known"] = torch.tensor([True, False])  # the second demo has no palette images
    outputs = policy(**inputs, focus=targets["position"])
    assert outputs["coarse_named"].shape == (2, NAMED_WORDS, *(cfg.c2f_voxels,) * 3)
    result, _ = policy.loss(outputs, targets)
    assert torch.isfinite(result["named_voxels"]) and result["named_voxels"] > 0
    result["translation_coarse"].backward(retain_graph=True)  # the action's loss does not move the head
    assert all(p.grad is None or not p.grad.any() for p in policy.named.parameters())
    result["total"].backward()
    assert policy.named.film.weight.grad.abs().sum() > 0  # each word's reading of the tokens is taught
    assert policy.named.presence.weight.grad.abs().sum() > 0  # and whether each word is said
    assert (policy.coarse.named_points is not None) == points


def test_named_voxels_needs_the_coarse_u_net_and_the_words():
    with pytest.raises(ValueError, match="named_voxels"):
        replace(DESIGNS["c2f"], named_voxels=1.0).validate()
    with pytest.raises(ValueError, match="named_voxels"):
        replace(DESIGNS["c2f-unet"], named_voxels=1.0, use_language=False).validate()
    with pytest.raises(ValueError, match="named_voxels"):
        replace(DESIGNS["c2f-unet"], named_voxels=-1.0).validate()
    with pytest.raises(ValueError, match="named_keypoints"):
        replace(DESIGNS["c2f-unet"], named_keypoints=True).validate()


def test_the_loss_teaches_the_point_onto_the_words_voxels_and_the_presence_of_each_word():
    voxels = Voxelizer((0.0, 0.0, 0.0, 1.0, 1.0, 1.0), 8)(torch.rand(1, 4000, 3), torch.rand(1, 4000, 3))
    targets = torch.zeros(1, NAMED_WORDS, 8, 8, 8)
    targets[0, 0, 2, 2, 2] = targets[0, 0, 2, 2, 3] = 1.0  # the first word: two voxels among hundreds
    known, said = torch.tensor([True]), torch.tensor([[6.0, -6.0, -6.0]])
    span = torch.ones(1, 3)
    flat = torch.zeros_like(targets)
    found = targets * 12.0
    assert (
        named_voxel_loss(flat, said, targets, voxels, known)
        > 5.0
        > 0.1
        > named_voxel_loss(found, said, targets, voxels, known)
    )
    # saying a second word that is not there costs; not saying the first costs
    assert named_voxel_loss(found, -said, targets, voxels, known) > 5.0
    error = {
        name: named_point_error(named_distribution(logits, voxels), targets, voxels, known, span)
        for name, logits in (("found", found), ("flat", flat))
    }
    assert error["found"]["named_error_m"] < 0.01 < 0.1 < error["flat"]["named_error_m"]
    assert named_point_error(named_distribution(found, voxels), targets, voxels, ~known, span) == {}
    assert named_voxel_loss(found, said, targets, voxels, torch.tensor([False])) == 0.0
