"""The Perceiver IO policy: shapes, gradients, ablation switches, masks, input checks, and that it learns."""

from dataclasses import replace

import pytest
import torch

from model.config import CONFIGS
from model.policy import PerceiverPolicy, losses

pytestmark = pytest.mark.unit

CFG = CONFIGS["tiny"].model
B = 2


def make_inputs(cfg=CFG, batch=B, seed=0):
    g = torch.Generator().manual_seed(seed)
    d = cfg.voxel_size
    mask = torch.zeros(batch, cfg.language_tokens, dtype=torch.bool)
    mask[:, :7] = True  # a short instruction, the rest padding
    return {
        "voxels": torch.randn(batch, 10, d, d, d, generator=g),
        "proprio": torch.randn(batch, 4, generator=g),
        "lang_tokens": torch.randn(batch, cfg.language_tokens, cfg.language_dim, generator=g),
        "lang_mask": mask,
        "skill": torch.randn(batch, cfg.skill_embed_dim, generator=g),
    }


def with_tokens_shifted(inputs, tokens, by=5.0):
    """The same inputs with the language features of some token positions (a slice) moved."""
    lang = inputs["lang_tokens"].clone()
    lang[:, tokens] += by
    return dict(inputs, lang_tokens=lang)


def make_targets(cfg=CFG, batch=B, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {
        "translation": torch.randint(0, cfg.voxel_size ** 3, (batch,), generator=g),
        "rotation": torch.randint(0, cfg.rotation_bins, (batch, 3), generator=g),
        "gripper": torch.randint(0, 2, (batch,), generator=g),
        "collision": torch.randint(0, 2, (batch,), generator=g),
    }


def make_policy(cfg=CFG, seed=0):
    torch.manual_seed(seed)
    return PerceiverPolicy(cfg)


def ablation(name):
    return CONFIGS["tiny"].with_ablation(name).model


@pytest.mark.parametrize("name", ["multi_lang", "obs_only", "obs_lang", "peract", "obs_skill"])
def test_output_shapes(name):
    cfg = ablation(name)
    out = make_policy(cfg)(**make_inputs(cfg))
    d = cfg.voxel_size
    assert out["translation"].shape == (B, d, d, d)
    assert out["rotation"].shape == (B, 3, cfg.rotation_bins)
    assert out["gripper"].shape == (B, 2)
    assert out["collision"].shape == (B, 2)
    assert all(torch.isfinite(v).all() for v in out.values())


def test_peract_row_reads_the_words_without_film():
    # PerAct's late fusion: no FiLM layer at all, yet other words give another heatmap (they reach
    # the Perceiver as tokens beside the voxels')
    cfg = ablation("peract")
    policy = make_policy(cfg).eval()
    assert not any("film" in name for name, _ in policy.named_parameters())
    inputs = make_inputs(cfg)
    other = {**inputs, "lang_tokens": torch.randn_like(inputs["lang_tokens"])}
    with torch.no_grad():
        assert not torch.allclose(policy(**inputs)["translation"], policy(**other)["translation"])


def test_losses_are_finite_and_gradients_reach_the_input_conv_and_film():
    policy = make_policy()
    result = losses(policy(**make_inputs()), make_targets())
    assert set(result) == {"translation", "rotation", "gripper", "collision", "total"}
    assert all(v.dim() == 0 and torch.isfinite(v) for v in result.values())
    parts = result["translation"] + result["rotation"] + result["gripper"] + result["collision"]
    assert torch.allclose(result["total"], parts)
    result["total"].backward()
    for param in (policy.input_conv[0].weight, policy.film.weight, policy.lang_proj.weight, policy.skill_proj.weight):
        assert param.grad is not None and torch.isfinite(param.grad).all() and param.grad.abs().sum() > 0


def test_obs_only_ignores_language_and_skill_while_the_full_model_uses_them():
    inputs, changed = make_inputs(seed=0), make_inputs(seed=1)
    swap = dict(inputs, lang_tokens=changed["lang_tokens"])
    swap_skill = dict(inputs, skill=changed["skill"])

    obs_only = make_policy(ablation("obs_only")).eval()
    with torch.no_grad():
        base = obs_only(**inputs)["translation"]
        assert torch.equal(base, obs_only(**swap)["translation"])
        assert torch.equal(base, obs_only(**swap_skill)["translation"])
        assert torch.equal(base, obs_only(inputs["voxels"], inputs["proprio"])["translation"])

    full = make_policy().eval()
    with torch.no_grad():
        base = full(**inputs)
        for other in (full(**swap), full(**swap_skill)):
            assert not torch.allclose(base["translation"], other["translation"])
            assert not torch.allclose(base["rotation"], other["rotation"])


def test_language_padding_is_masked_out():
    inputs = make_inputs()
    padded = inputs["lang_tokens"].clone()
    padded[~inputs["lang_mask"]] = 100.0  # garbage where the mask says padding
    policy = make_policy().eval()
    with torch.no_grad():
        base = policy(**inputs)
        other = policy(**dict(inputs, lang_tokens=padded))
    for key in base:
        assert torch.allclose(base[key], other[key], atol=1e-5), key


def patchify_input(policy, inputs):
    """The voxel features as they enter the patchify conv (after FiLM)."""
    seen = []
    handle = policy.patchify.register_forward_pre_hook(lambda module, args: seen.append(args[0]))
    with torch.no_grad():
        policy(**inputs)
    handle.remove()
    return seen[0]


def test_film_conditions_the_voxel_features_before_patchifying():
    inputs, changed = make_inputs(seed=0), make_inputs(seed=1)
    other = dict(inputs, lang_tokens=changed["lang_tokens"], skill=changed["skill"])
    policy = make_policy().eval()
    # Zero-initialised FiLM is the identity: training starts from the unconditioned features.
    assert torch.equal(patchify_input(policy, inputs), patchify_input(policy, other))
    with torch.no_grad():
        policy.film.weight.normal_(std=0.1)
    assert not torch.allclose(patchify_input(policy, inputs), patchify_input(policy, other))

    no_film = make_policy(replace(CFG, film=False)).eval()
    assert no_film.film is None
    assert torch.equal(patchify_input(no_film, inputs), patchify_input(no_film, other))


def late_film_effect(policy, inputs):
    """What the late FiLM did to the full-resolution features: translation conv input - final conv output."""
    seen = {}
    hooks = [policy.final_conv.register_forward_hook(lambda module, args, out: seen.update(before=out)),
             policy.translation_conv.register_forward_pre_hook(lambda module, args: seen.update(after=args[0]))]
    with torch.no_grad():
        policy(**inputs)
    for hook in hooks:
        hook.remove()
    return seen["after"] - seen["before"]


def test_late_film_conditions_the_features_the_heatmap_is_read_from():
    inputs, changed = make_inputs(seed=0), make_inputs(seed=1)
    late, plain = make_policy(replace(CFG, late_film=True)).eval(), make_policy().eval()
    assert plain.late_film is None
    # zero-initialised, the late FiLM is the identity: the same weights give the same heatmap
    plain.load_state_dict({k: v for k, v in late.state_dict().items() if not k.startswith("late_film.")})
    with torch.no_grad():
        assert torch.allclose(late(**inputs)["translation"], plain(**inputs)["translation"])
        late.late_film.weight.normal_(std=0.1)
    other_words = dict(inputs, lang_tokens=changed["lang_tokens"])
    assert late_film_effect(late, inputs).abs().max() > 0
    assert not torch.allclose(late_film_effect(late, inputs), late_film_effect(late, other_words))
    late.train()
    losses(late(**inputs), make_targets())["total"].backward()
    assert late.late_film.weight.grad.abs().sum() > 0


def film_condition(policy, inputs):
    """The condition the early FiLM reads: [pooled language, skill]."""
    seen = {}
    hook = policy.film.register_forward_hook(lambda module, args, out: seen.update(condition=args[0]))
    with torch.no_grad():
        policy(**inputs)
    hook.remove()
    return seen["condition"]


def test_eval_mode_is_deterministic():
    policy = make_policy().eval()
    inputs = make_inputs()
    with torch.no_grad():
        a, b = policy(**inputs), policy(**inputs)
    assert all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("change, message", [
    ({"lang_tokens": None}, "lang_tokens is required (the config has use_language=True)"),
    ({"lang_mask": None}, "lang_mask is required"),
    ({"skill": None}, "skill is required (the config has use_skill=True)"),
    ({"voxels": torch.zeros(B, 10, 8, 8, 8)}, "voxels must have shape"),
    ({"voxels": torch.zeros(10, 20, 20, 20)}, "voxels must be a"),
    ({"proprio": torch.zeros(B, 5)}, "proprio must have shape (B, 4)"),
    ({"proprio": torch.zeros(B + 1, 4)}, "proprio must have shape (B, 4) with B=2"),
    ({"lang_tokens": torch.zeros(B, 77, 256)}, "lang_tokens must have shape (B, 77, 384)"),
    ({"skill": torch.zeros(B, 3)}, "skill must have shape"),
])
def test_missing_or_misshapen_input_raises_a_clear_error(change, message):
    policy = make_policy()
    with pytest.raises(ValueError) as error:
        policy(**dict(make_inputs(), **change))
    assert message in str(error.value)


def test_losses_reject_misshapen_targets():
    policy = make_policy()
    outputs = policy(**make_inputs())
    with pytest.raises(ValueError, match="rotation"):
        losses(outputs, dict(make_targets(), rotation=torch.zeros(B, dtype=torch.long)))
    with pytest.raises(ValueError, match="gripper"):
        losses(outputs, {k: v for k, v in make_targets().items() if k != "gripper"})


@pytest.mark.integration
@pytest.mark.parametrize("final_conv_kernel", [3, 1])  # PerAct's, and the cheap one
def test_a_tiny_policy_overfits_one_batch(final_conv_kernel):
    policy = make_policy(replace(CFG, dropout=0.0, final_conv_kernel=final_conv_kernel))
    inputs, targets = make_inputs(), make_targets()
    optimizer = torch.optim.Adam(policy.parameters(), lr=2e-3)
    first = total = None
    for _ in range(150):
        result = losses(policy(**inputs), targets)
        if first is None:
            first, total = result["translation"].item(), result["total"].item()
        if result["translation"].item() < 0.1 * first:
            break
        optimizer.zero_grad()
        result["total"].backward()
        optimizer.step()
    assert result["translation"].item() < 0.1 * first, (first, result["translation"].item())
    assert result["total"].item() < total  # the other heads learn along


def test_an_unsupported_final_conv_kernel_is_a_clear_error():
    with pytest.raises(ValueError, match="final_conv_kernel"):
        make_policy(replace(CFG, final_conv_kernel=2))


@pytest.mark.integration
def test_hover_head_learns_how_high_above_the_voxel_to_act():
    policy = make_policy(replace(CFG, dropout=0.0, hover_heights=(0.08, 0.12)))
    inputs, targets = make_inputs(), make_targets()
    assert policy(**inputs)["hover"].shape == (B, 3)  # none, 8 cm, 12 cm
    targets["hover"] = torch.tensor([2, 0])
    optimizer = torch.optim.Adam(policy.parameters(), lr=2e-3)
    for _ in range(60):
        result = losses(policy(**inputs), targets)
        optimizer.zero_grad()
        result["total"].backward()
        optimizer.step()
    assert torch.equal(policy(**inputs)["hover"].argmax(-1), targets["hover"])
    assert result["hover"].item() < 0.1
    with pytest.raises(ValueError, match="target 'hover'"):
        losses(policy(**inputs), make_targets())
    assert "hover" not in make_policy()(**inputs)  # off by default: earlier checkpoints load as they were
    with pytest.raises(ValueError, match="hover_heights"):
        make_policy(replace(CFG, hover_heights=(0.1, -0.1)))


def _fit_translation(policy, inputs, targets, steps=150):
    optimizer = torch.optim.Adam(policy.parameters(), lr=2e-3)
    policy.train()
    for _ in range(steps):
        result = losses(policy(**inputs), targets)
        optimizer.zero_grad()
        result["total"].backward()
        optimizer.step()
    with torch.no_grad():
        return policy.eval()(**inputs)["translation"].flatten(1).argmax(1).tolist()
