"""Action targets: translation indices, the sub-voxel readouts, rotation bins and the SE(3) augmentation."""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from model.targets import (
    augment_se3,
    bins_to_quaternion,
    fine_heatmap,
    half_voxel_shift,
    hover_target,
    index_to_position,
    local_mean_position,
    quaternion_to_bins,
    translation_index,
)
from model.voxel import Voxelizer

BOUNDS = (-0.3, -0.5, 0.6, 0.7, 0.5, 1.6)


def test_translation_index_round_trip():
    vox = Voxelizer(BOUNDS, 40)
    positions = torch.tensor([[0.1, 0.2, 0.9], [-0.29, 0.49, 1.59]])
    back = index_to_position(vox, translation_index(vox, positions))
    assert (back - positions).abs().max() <= 0.0125 + 1e-6  # half a 2.5 cm voxel


def test_local_mean_readout_is_the_centre_of_a_sure_voxel_and_between_two_equal_ones():
    vox = Voxelizer(BOUNDS, 10)
    flat = torch.tensor([(3 * 10 + 5) * 10 + 4, 0])  # an inner voxel, and the grid's corner
    logits = torch.full((2, 10, 10, 10), -50.0)
    logits[0, 3, 5, 4] = 50.0  # sure of one voxel
    logits[1, 0, 0, 0] = logits[1, 1, 0, 0] = 10.0  # split between the corner and its x neighbour
    low, cell = vox.bounds[:3].expand(2, 3), vox.cell.expand(2, 3)
    sure, split = local_mean_position(logits, flat, low, cell)
    assert torch.allclose(sure, index_to_position(vox, flat[:1])[0], atol=1e-5)
    corner, neighbour = index_to_position(vox, torch.tensor([0, 100]))
    assert torch.allclose(split, (corner + neighbour) / 2, atol=1e-5)  # half a voxel along x, inside the grid
    far = torch.full((1, 10, 10, 10), -50.0)
    far[0, 9, 9, 9] = 50.0  # outside the window around the corner: it does not count
    assert torch.allclose(local_mean_position(far, flat[1:], low[:1], cell[:1])[0], corner, atol=0.06)


def test_fine_heatmap_of_a_scene_and_its_half_voxel_shift_finds_the_half_voxel_a_point_lies_in():
    vox, fine = Voxelizer(BOUNDS, 10), Voxelizer(BOUNDS, 20)
    rng = np.random.default_rng(0)
    low, high = np.asarray(BOUNDS[:3]), np.asarray(BOUNDS[3:])
    points = torch.as_tensor(rng.uniform(low + 0.11, high - 0.11, size=(16, 3)), dtype=torch.float32)

    def sure_of(cells):  # a heatmap certain of each point's voxel
        heat = torch.zeros(len(points), 10, 10, 10)
        heat[torch.arange(len(points)), cells[:, 0], cells[:, 1], cells[:, 2]] = 1.0
        return heat

    plain = sure_of(vox.indices(points))
    shifted = sure_of(vox.indices(points + half_voxel_shift(vox)))  # where the shifted scene puts it
    heat = fine_heatmap(plain, shifted)
    best = heat.flatten(1).argmax(1)
    assert torch.equal(
        heat.flatten(1).max(1).values, torch.full((len(points),), 2.0)
    )  # both agree on one fine cell
    cell = index_to_position(fine, best)
    assert (cell - points).abs().max() <= float(fine.cell.max()) / 2 + 1e-6  # the fine cell holds the point
    read = local_mean_position(
        heat.log(),
        best,
        fine.bounds[:3].expand(len(points), 3),
        fine.cell.expand(len(points), 3),
        radius=2,
    )
    assert (read - points).abs().max() <= float(
        vox.cell.max()
    ) / 2  # a quarter voxel better than the plain grid
    assert (index_to_position(vox, translation_index(vox, points)) - points).abs().max() > float(
        fine.cell.max()
    ) / 2


def test_a_hover_keyframe_is_learned_as_the_keyframe_below_it():
    grasp, heights = np.array([0.2, 0.1, 0.8]), (0.1, 0.15)
    position, hover = hover_target(grasp + [0.004, 0.0, 0.152], grasp, heights)
    assert np.allclose(position, grasp) and hover == 2
    # not straight above (2 cm aside), at no listed height, or the last keyframe: its own position, class 0
    for off, following in (([0.02, 0.0, 0.1], grasp), ([0.0, 0.0, 0.125], grasp), ([0.0, 0.0, 0.1], None)):
        position, hover = hover_target(grasp + off, following, heights)
        assert np.allclose(position, grasp + off) and hover == 0


@pytest.mark.parametrize("euler", [(180, 0, 30), (-180, 0, -90), (90, 0, 90), (180, 10, 5)])
def test_rotation_bins_round_trip_within_half_a_bin(euler):
    quat = Rotation.from_euler("xyz", euler, degrees=True).as_quat()
    back = bins_to_quaternion(quaternion_to_bins(quat, 72), 72)
    angle = (Rotation.from_quat(quat).inv() * Rotation.from_quat(back)).magnitude()
    assert np.degrees(angle) <= 2.5 * np.sqrt(3) + 1e-6


def test_augmentation_moves_points_and_targets_together():
    rng = np.random.default_rng(0)
    target = np.array([[0.2, 0.1, 0.9]])
    quat = np.array([Rotation.from_euler("xyz", (180, 0, 0), degrees=True).as_quat()])
    points = torch.tensor([[[0.2, 0.1, 0.9], [0.0, 0.0, 1.0]]], dtype=torch.float32)
    new_points, new_target, new_quat = augment_se3(points, target, quat, BOUNDS, rng, 0.125, 45.0, 5.0)
    assert np.allclose(new_points[0, 0].numpy(), new_target[0], atol=1e-5)
    assert not np.allclose(new_target, target)
    lo, hi = np.array(BOUNDS[:3]), np.array(BOUNDS[3:])
    assert np.all(new_target >= lo) and np.all(new_target <= hi)
    yaw = (Rotation.from_quat(new_quat[0]) * Rotation.from_quat(quat[0]).inv()).as_euler("xyz", degrees=True)[
        2
    ]
    assert abs(yaw) <= 45 + 1e-6 and abs(round(yaw / 5) * 5 - yaw) < 1e-6
