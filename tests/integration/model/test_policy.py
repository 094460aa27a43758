"""Each bottom level learns: a tiny policy overfits one batch; the hover head learns its heights."""

from dataclasses import replace

import pytest
import torch

from tests.support.policy_inputs import (
    CFG,
    DESIGNS,
    B,
    make_inputs,
    make_policy,
    make_targets,
)


def train_until(policy, inputs, targets, key, fraction, steps, focus=None):
    """Adam on one batch until the loss `key` is under `fraction` of its first value or `steps` run
    out: (the first losses as floats, the last losses)."""
    optimizer = torch.optim.Adam(policy.parameters(), lr=2e-3)
    start = None
    for _ in range(steps):
        result, _ = policy.loss(policy(**inputs, focus=focus), targets)
        start = start or {name: value.item() for name, value in result.items()}
        if result[key].item() < fraction * start[key]:
            break
        optimizer.zero_grad()
        result["total"].backward()
        optimizer.step()
    return start, result


# c2f-unet's fine level is c2f's (tested there); its own part, the U-Net coarse level, has its test below
@pytest.mark.parametrize("design", ["perceiver", "c2f", "views"])
def test_a_tiny_policy_overfits_one_batch(design):
    cfg = replace(DESIGNS[design], dropout=0.0)
    policy = make_policy(cfg)
    inputs, targets = make_inputs(), make_targets()
    start, result = train_until(policy, inputs, targets, "translation", 0.1, 200, focus=targets["position"])
    first, total = start["translation"], start["total"]
    assert result["translation"].item() < 0.1 * first, (first, result["translation"].item())
    assert result["total"].item() < total  # the other heads learn along
    with torch.no_grad():  # and at inference, looking where it chose, it puts the action in the target's cell
        out = policy.eval()(**inputs)
    best = policy.snap(targets["position"])
    chosen = (
        out["translation_low"]
        + (
            torch.stack(
                torch.unravel_index(out["translation"].flatten(1).argmax(1), out["translation"].shape[1:]), -1
            )
            + 0.5
        )
        * out["translation_cell"]
    )
    # c2f learns from crops jittered by up to a coarse cell: after 200 steps, within one fine cell
    slack = out["translation_cell"] if design == "c2f" else torch.zeros_like(chosen)
    assert ((chosen - best).abs() <= slack + 1e-4).all(), (chosen, best)


def test_the_u_net_coarse_level_overfits_one_batch_and_centres_the_fine_grid_on_the_target():
    cfg = replace(DESIGNS["c2f-unet"], dropout=0.0)
    policy = make_policy(cfg)
    inputs, targets = make_inputs(), make_targets()
    start, result = train_until(
        policy, inputs, targets, "translation_coarse", 0.05, 100, focus=targets["position"]
    )
    first = start["translation_coarse"]
    assert result["translation_coarse"].item() < 0.05 * first, (first, result["translation_coarse"].item())
    with torch.no_grad():  # acting, the fine grid is centred on the coarse cell that holds the target
        out = policy.eval()(**inputs)
    coarse_cell = out["coarse_cell"]
    centre = out["translation_low"] + cfg.c2f_extent / 2
    assert ((centre - targets["position"]).abs() <= coarse_cell / 2 + 1e-5).all(), (
        centre,
        targets["position"],
    )


def test_the_perceiver_overfits_with_the_cheap_final_conv_too():
    policy = make_policy(replace(CFG, dropout=0.0, final_conv_kernel=1))
    inputs, targets = make_inputs(), make_targets()
    start, result = train_until(policy, inputs, targets, "translation", 0.1, 150)
    assert result["translation"].item() < 0.1 * start["translation"]


@pytest.mark.parametrize("design", ["perceiver", "c2f"])
def test_hover_head_learns_how_high_above_the_voxel_to_act(design):
    cfg = replace(DESIGNS[design], dropout=0.0, hover_heights=(0.08, 0.12))
    policy = make_policy(cfg)
    inputs, targets = make_inputs(cfg), make_targets(cfg)
    focus = targets["position"] if design == "c2f" else None
    assert policy(**inputs, focus=focus)["hover"].shape == (B, 3)  # none, 8 cm, 12 cm
    targets["hover"] = torch.tensor([2, 0])
    _, result = train_until(policy, inputs, targets, "hover", 0.0, 60, focus=focus)  # all 60 steps
    assert torch.equal(policy(**inputs, focus=focus)["hover"].argmax(-1), targets["hover"])
    assert result["hover"].item() < 0.1
    with pytest.raises(ValueError, match="target 'hover'"):
        policy.loss(policy(**inputs), make_targets())
    assert "hover" not in make_policy()(**inputs)  # off by default: earlier checkpoints load as they were
    with pytest.raises(ValueError, match="hover_heights"):
        make_policy(replace(CFG, hover_heights=(0.1, -0.1)))
