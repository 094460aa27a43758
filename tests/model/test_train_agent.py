"""Training end to end on real (small) demos, checkpoints, resume, and the acting agent."""

import json
from dataclasses import replace

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from model.agent import Agent
from model.bc import ImageBCPolicy
from model.checkpoint import CheckpointError, export_for_inference, load_checkpoint, save_checkpoint
from model.config import CONFIGS, get_config
from model.text import ClipTextEncoder, MiniLMTextEncoder, TextEncoderMismatchError
from model.dataset import DemoDataset
from model.network import ExPerActNet
from model.targets import translation_index
from model.train import evaluate, make_batch, train, warm_start
from model.voxel import Voxelizer
from sim.demo import record_demo, save_demo
from sim.env import TaskEnv

TASKS = ("meat_off_grill", "turn_tap")


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    root = tmp_path_factory.mktemp("demos")
    for task in TASKS:
        save_demo(record_demo(task, 0, image_size=64, frame_every=20), root)
    return root


@pytest.fixture(scope="module")
def encoder():
    return MiniLMTextEncoder()  # the default configs' encoder


@pytest.fixture(scope="module")
def clip():
    """CLIP's tower seeded at random: the text_features choices (embedding, both) are CLIP's."""
    with pytest.warns(UserWarning, match="RANDOMLY INITIALISED"):
        return ClipTextEncoder(random_seed=0)


def tiny(steps, **train_changes):
    cfg = CONFIGS["tiny"]
    return replace(cfg, model=replace(cfg.model, dropout=0.0),
                   train=replace(cfg.train, steps=steps, **train_changes))


def clip_tiny(steps, **model_changes):
    config = tiny(steps)
    return replace(config, model=replace(config.model, text_encoder="clip-random", **model_changes))


def metrics(run):
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def steer_gripper(agent, says, calls=None, name=None):
    """Make the agent's gripper head say what `says["open"]` tells it: closed (0) or open (1);
    each policy pass appends `name` to `calls`."""
    def bottom(batch, *args, _own=agent.net.bottom_level):
        if calls is not None:
            calls.append(name)
        outputs = _own(batch, *args)
        opens = torch.tensor([-5.0, 5.0] if says["open"] else [5.0, -5.0])
        return {**outputs, "gripper": opens.expand(len(batch.proprio), 2)}
    agent.net.bottom_level = bottom


@pytest.fixture(scope="module")
def overfit_run(demos, encoder, tmp_path_factory):
    run = tmp_path_factory.mktemp("overfit")
    config = tiny(500, augment=False, multi_language=False, lr=5e-3, batch_size=4, log_every=10,
                  checkpoint_every=100)
    torch.manual_seed(config.train.seed)
    before = evaluate(ExPerActNet(config.model), DemoDataset(demos, demo_augmentation=False), config, encoder)["loss"]
    train(config, demos, run, progress=False, encoder=encoder, demo_augmentation=False)
    return run, config, before


def test_full_model_overfits_a_tiny_set(overfit_run, demos, encoder):
    run, config, before = overfit_run
    agent = Agent.load(run / "checkpoint.pt", encoder=encoder)
    after = evaluate(agent.net, DemoDataset(demos, demo_augmentation=False), config, encoder)["loss"]
    assert after["total"] <= 0.1 * before["total"], (before, after)
    assert after["translation"] <= 0.1 * before["translation"], (before, after)


def test_more_than_one_code_in_use_after_two_tasks(overfit_run, demos, encoder):
    run, config, _ = overfit_run
    agent = Agent.load(run / "checkpoint.pt", encoder=encoder)
    dataset = DemoDataset(demos, demo_augmentation=False)
    codes = evaluate(agent.net, dataset, config, encoder)["codes"]
    assert len(codes) == len(dataset) and len(set(codes)) > 1


def test_checkpoint_round_trips_to_identical_outputs(overfit_run, encoder):
    run, config, _ = overfit_run
    state = load_checkpoint(run / "checkpoint.pt")
    assert state["config"] == config.to_dict()
    assert state["text_encoder"] == encoder.identity.to_dict()
    assert state["provenance"]["steps"] == 500 and state["provenance"]["demos"] == 2
    with TaskEnv("meat_off_grill", image_size=64) as env:
        observation = env.reset(3)
        results = []
        for _ in range(2):
            agent = Agent.load(run / "checkpoint.pt", encoder=encoder)
            results.append(agent.act(observation, env.instructions[0]))
    (a1, t1), (a2, t2) = results
    assert a1 == a2 and t1.to_dict() == t2.to_dict()


def test_forcing_a_code_and_bad_inputs(overfit_run, encoder):
    agent = Agent.load(overfit_run[0] / "checkpoint.pt", encoder=encoder)
    with TaskEnv("meat_off_grill", image_size=64) as env:
        observation = env.reset(0)
        _, trace = agent.act(observation, env.instructions[0], force_code=2)
        assert trace.code == 2 and trace.forced
        with pytest.raises(ValueError, match="out of range"):
            agent.act(observation, env.instructions[0], force_code=agent.codebook_size)
        with pytest.raises(ValueError, match="empty"):
            agent.act(observation, "   ")
        wrong = TaskEnv("meat_off_grill", image_size=32)
        with pytest.raises(ValueError, match="images must be 64 x 64"):
            agent.act(wrong.reset(0), env.instructions[0])
        wrong.close()


def test_local_mean_readout_acts_within_a_voxel_of_the_best_voxels_centre(overfit_run, encoder):
    centre_agent = Agent.load(overfit_run[0] / "checkpoint.pt", encoder=encoder)
    local_agent = Agent.load(overfit_run[0] / "checkpoint.pt", encoder=encoder, readout="local_mean")
    with TaskEnv("meat_off_grill", image_size=64) as env:
        observation = env.reset(0)
        centre, trace = centre_agent.act(observation, env.instructions[0])
        local, _ = local_agent.act(observation, env.instructions[0])
    assert centre.position == pytest.approx(trace.translation_top[0]["position"])  # argmax: the voxel centre
    step = float(local_agent.voxelizer.voxel_size.max())
    assert all(abs(a - b) <= step for a, b in zip(local.position, centre.position))
    assert local.quaternion == pytest.approx(centre.quaternion) and local.gripper_open == centre.gripper_open
    with pytest.raises(ValueError, match="unknown readout"):
        Agent.load(overfit_run[0] / "checkpoint.pt", encoder=encoder, readout="mode")


def test_shift_mean_readout_adds_a_pass_over_the_scene_shifted_by_half_a_voxel(overfit_run, encoder):
    centre_agent = Agent.load(overfit_run[0] / "checkpoint.pt", encoder=encoder)
    shift_agent = Agent.load(overfit_run[0] / "checkpoint.pt", encoder=encoder, readout="shift_mean")
    passes, tops = [], []
    bottom, top = shift_agent.net.bottom_level, shift_agent.net.top_level
    shift_agent.net.bottom_level = lambda batch, *args: passes.append(batch.voxels.clone()) or bottom(batch, *args)
    shift_agent.net.top_level = lambda batch, *args: tops.append(1) or top(batch, *args)
    with TaskEnv("meat_off_grill", image_size=64) as env:
        observation = env.reset(0)
        centre, centre_trace = centre_agent.act(observation, env.instructions[0])
        shifted, trace = shift_agent.act(observation, env.instructions[0])
    assert len(passes) == 2 and not torch.equal(passes[0], passes[1])  # the second grid holds the shifted scene
    assert len(tops) == 1  # the top level once: its code stands for both passes
    assert torch.equal(passes[0][0], centre_agent.last_voxels)
    step = float(shift_agent.voxelizer.voxel_size.max())
    assert all(abs(a - b) <= step for a, b in zip(shifted.position, centre.position))
    assert shifted.quaternion == pytest.approx(centre.quaternion) and shifted.gripper_open == centre.gripper_open
    assert trace.code == centre_trace.code  # the top level sees images: one code for both passes
    bc = replace(CONFIGS["tiny"], model=replace(CONFIGS["tiny"].model, policy="image_bc", use_skill=False))
    with pytest.raises(ValueError, match="reads no voxels"):
        Agent(ExPerActNet(bc.model), bc, encoder, readout="shift_mean")


def test_shift_press_reads_the_shifted_heatmap_only_where_an_empty_closed_gripper_stays_closed(
        overfit_run, demos, encoder, tmp_path):
    # untrained weights: a flat heatmap, so that every readout reads another position
    torch.manual_seed(1)
    path = save_checkpoint(tmp_path / "flat.pt", {**load_checkpoint(overfit_run[0] / "checkpoint.pt"),
                                                  "weights": ExPerActNet(overfit_run[1].model).state_dict()})
    readouts = ("argmax", "local_mean", "shift_mean", "shift_press")
    agents = {readout: Agent.load(path, encoder=encoder, readout=readout) for readout in readouts}
    passes, says = [], {"open": False}
    for readout, agent in agents.items():
        steer_gripper(agent, says, passes, readout)
    with TaskEnv("meat_off_grill", image_size=64) as env:
        opened, instruction = env.reset(0), env.instructions[0]
    pressing = replace(opened, gripper_open=0.0, finger_positions=np.zeros(2))  # closed on nothing
    holding = replace(opened, gripper_open=0.0, finger_positions=np.full(2, 0.01))  # closed on a 2 cm thing
    for observation, opens, fine in ((opened, False, False), (pressing, True, False), (pressing, False, True),
                                     (holding, False, False)):
        says["open"] = opens
        actions = {}
        for readout, agent in agents.items():
            agent.reset()
            actions[readout], _ = agent.act(observation, instruction)
        assert passes.count("shift_press") == (2 if fine else 1)  # the second pass only where it is read
        passes.clear()
        expected = actions["shift_mean" if fine else "local_mean"]
        assert actions["shift_press"].position == pytest.approx(expected.position, abs=1e-6)
        assert actions["shift_press"].gripper_open == opens
        apart = {readout: max(abs(a - b) for a, b in zip(action.position, actions["shift_press"].position))
                 for readout, action in actions.items()}
        assert min(apart[r] for r in readouts if r not in ("shift_press", "shift_mean" if fine else "local_mean")) > 1e-5
    # offline (`experact fit --readout`): the fine read exactly on the transitions whose input has
    # the gripper closed on nothing (push_buttons presses; never meat_off_grill or turn_tap)
    save_demo(record_demo("push_buttons", 0, image_size=64, frame_every=20), tmp_path / "with_presses")
    for task in TASKS:
        (tmp_path / "with_presses" / task).symlink_to(demos / task)
    dataset = DemoDataset(tmp_path / "with_presses", demo_augmentation=False)
    says["open"] = False
    net = agents["local_mean"].net
    reads = {readout: np.array(evaluate(net, dataset, overfit_run[1], encoder, readout=readout)["predicted_position"])
             for readout in readouts}
    as_shift = np.abs(reads["shift_press"] - reads["shift_mean"]).max(1) < 1e-6
    as_local = np.abs(reads["shift_press"] - reads["local_mean"]).max(1) < 1e-6
    steps = [dataset.demos[t.demo].steps[t.step] for t in dataset.transitions]
    presses = np.array([s["gripper_open"] < 0.5 and sum(s["finger_positions"]) < 0.005 for s in steps])
    assert presses.any() and not presses.all()
    assert as_shift[presses].all() and as_local[~presses].all()
    assert not as_local[presses].all()  # the two reads differ there


def test_an_exported_checkpoint_carries_its_readout(overfit_run, encoder, tmp_path):
    # untrained weights: a flat heatmap, so the local mean lies well away from the best voxel's centre
    state = load_checkpoint(overfit_run[0] / "checkpoint.pt")
    torch.manual_seed(1)
    source = save_checkpoint(tmp_path / "source.pt", {**state, "weights": ExPerActNet(overfit_run[1].model).state_dict()})
    local = export_for_inference(source, tmp_path / "local.pt", {"readout": "local_mean"})
    again = export_for_inference(local, tmp_path / "again.pt")  # a copy of the copy keeps it
    plain = export_for_inference(source, tmp_path / "plain.pt")
    assert Agent.load(source, encoder=encoder).readout == "argmax"  # a training checkpoint names none
    assert Agent.load(plain, encoder=encoder).readout == "argmax"
    assert Agent.load(local, encoder=encoder).readout == Agent.load(again, encoder=encoder).readout == "local_mean"
    told = Agent.load(local, encoder=encoder, readout="argmax")
    with TaskEnv("meat_off_grill", image_size=64) as env:
        observation = env.reset(0)
        carried, _ = Agent.load(local, encoder=encoder).act(observation, env.instructions[0])
        chosen, _ = Agent.load(plain, encoder=encoder, readout="local_mean").act(observation, env.instructions[0])
        centre, trace = told.act(observation, env.instructions[0])
    assert carried.position == pytest.approx(chosen.position)
    assert centre.position == pytest.approx(trace.translation_top[0]["position"])
    assert max(abs(a - b) for a, b in zip(carried.position, centre.position)) > 1e-5  # float32 noise: ~1e-7


def test_the_grasp_axis_prior_reads_a_grasp_on_the_approach_axis_and_nothing_else(overfit_run, encoder, tmp_path):
    # untrained weights: a nearly flat heatmap, so a tight prior decides where a grasp goes
    torch.manual_seed(1)
    state = load_checkpoint(overfit_run[0] / "checkpoint.pt")
    path = save_checkpoint(tmp_path / "flat.pt", {**state, "weights": ExPerActNet(overfit_run[1].model).state_dict()})
    plain = Agent.load(path, encoder=encoder)
    prior = Agent.load(path, encoder=encoder, grasp_axis=0.01)
    says = {"open": False}
    for agent in (plain, prior):
        steer_gripper(agent, says)
    with TaskEnv("meat_off_grill", image_size=64) as env:
        opened, instruction = env.reset(0), env.instructions[0]
    assert opened.gripper_open > 0.5
    closed = replace(opened, gripper_open=0.0, finger_positions=np.zeros(2))

    def both(observation):
        plain.reset(), prior.reset()
        return plain.act(observation, instruction), prior.act(observation, instruction)

    (free, free_trace), (grasp, trace) = both(opened)  # open now, the action closes: a grasp
    origin = np.asarray(opened.gripper_pose[:3])
    axis = Rotation.from_quat(opened.gripper_pose[3:]).apply([0.0, 0.0, 1.0])

    def on_axis(action):
        rel = np.asarray(action.position) - origin
        return float(rel @ axis), float(np.linalg.norm(rel - (rel @ axis) * axis))
    along, off = on_axis(grasp)
    voxel = float(prior.voxelizer.voxel_size.max())
    assert -0.02 <= along <= 0.20 and off <= voxel * 3 ** 0.5 / 2  # the voxel nearest the axis, within reach
    assert on_axis(free)[1] > off and trace.grasp_axis_prior and not free_trace.grasp_axis_prior
    assert grasp.quaternion == pytest.approx(free.quaternion) and not grasp.gripper_open
    for observation, opens in ((opened, True), (closed, False)):  # no grasp: the prior reads nothing
        says["open"] = opens
        (a, _), (b, trace) = both(observation)
        assert b.position == pytest.approx(a.position) and not trace.grasp_axis_prior
    for bad in (-0.01, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="grasp_axis"):
            Agent.load(path, encoder=encoder, grasp_axis=bad)
    carried = export_for_inference(path, tmp_path / "carried.pt", {"grasp_axis": 0.01})
    assert Agent.load(carried, encoder=encoder).grasp_axis == 0.01 and plain.grasp_axis == 0.0
    assert Agent.load(carried, encoder=encoder, grasp_axis=0.0).grasp_axis == 0.0


@pytest.mark.parametrize("readout", ["argmax", "shift_mean"])
def test_an_action_that_would_leave_the_arm_where_it_is_goes_to_the_best_voxel_beyond_the_radius(overfit_run,
                                                                                                  encoder, readout):
    plain = Agent.load(overfit_run[0] / "checkpoint.pt", encoder=encoder, readout=readout)
    moving = Agent.load(overfit_run[0] / "checkpoint.pt", encoder=encoder, no_op_radius=0.05, readout=readout)
    with TaskEnv("meat_off_grill", image_size=64) as env:
        observation, instruction = env.reset(0), env.instructions[0]
        first, _ = plain.act(observation, instruction)
        assert first.gripper_open == (observation.gripper_open > 0.5)  # so only the pose decides
        # The same images with the arm already at the pose the agent asks for: the network's
        # inputs are unchanged (the gripper pose is not one), so it asks for it again.
        there = replace(observation, gripper_pose=np.array([*first.position, *first.quaternion]))
        plain.reset()
        again, plain_trace = plain.act(there, instruction)
        moved, trace = moving.act(there, instruction)
    assert again.position == pytest.approx(first.position) and not plain_trace.no_op_avoided
    assert trace.no_op_avoided
    assert np.linalg.norm(np.subtract(moved.position, first.position)) > 0.05
    assert moved.quaternion == pytest.approx(first.quaternion) and moved.gripper_open == first.gripper_open
    for mine, theirs in zip(trace.translation_top, plain_trace.translation_top, strict=True):  # the same heatmap
        assert mine["position"] == pytest.approx(theirs["position"])
        assert mine["probability"] == pytest.approx(theirs["probability"])
    with pytest.raises(ValueError, match="no_op_radius"):
        Agent.load(overfit_run[0] / "checkpoint.pt", encoder=encoder, no_op_radius=-0.1)


def test_fingerprint_mismatch_is_a_clear_error(overfit_run, tmp_path):
    state = load_checkpoint(overfit_run[0] / "checkpoint.pt")
    state["text_encoder"]["fingerprint"] = "feedfacefeedface"
    state["text_encoder"]["probe"] = tuple(v + 0.01 for v in state["text_encoder"]["probe"])  # another encoder
    path = tmp_path / "foreign.pt"
    torch.save(state, path)
    with pytest.raises(TextEncoderMismatchError, match="feedfacefeedface"):
        Agent.load(path, encoder=MiniLMTextEncoder())


def test_a_model_on_embedding_features_brings_its_own_encoder(demos, clip, tmp_path):
    config = clip_tiny(2, text_features="embedding")
    config = replace(config, name="tiny:text_encoder=clip-random:text_features=embedding")
    with pytest.raises(ValueError, match="'embedding' features"):
        train(config, demos, tmp_path / "wrong", progress=False, encoder=clip)
    with pytest.warns(UserWarning):
        train(config, demos, tmp_path / "run", progress=False)
    state = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert state["text_encoder"]["features"] == "embedding"
    with pytest.warns(UserWarning):
        agent = Agent.load(tmp_path / "run" / "checkpoint.pt")  # builds the encoder the model reads
    assert agent.encoder.features == "embedding"
    with pytest.raises(TextEncoderMismatchError, match="'embedding' features"):
        Agent.load(tmp_path / "run" / "checkpoint.pt", encoder=clip)
    with pytest.raises(ValueError, match="unknown text_features"):
        get_config("tiny:text_encoder=clip-random:text_features=middle")
    with pytest.raises(ValueError, match="MiniLM is read at its last layer"):
        get_config("tiny:text_features=embedding")


def test_a_checkpoint_trained_on_one_encoder_refuses_another(demos, encoder, clip, tmp_path):
    train(tiny(2), demos, tmp_path, progress=False, encoder=encoder)
    state = load_checkpoint(tmp_path / "checkpoint.pt")
    assert state["text_encoder"]["name"] == "all-MiniLM-L6-v2" and state["text_encoder"]["weights_sha256"]
    with pytest.raises(TextEncoderMismatchError, match="all-MiniLM-L6-v2"):
        Agent.load(tmp_path / "checkpoint.pt", encoder=clip)
    with pytest.raises(ValueError, match="384"):  # a config on one encoder, trained with another
        train(tiny(2), demos, tmp_path / "other", progress=False, encoder=clip)
    assert Agent.load(tmp_path / "checkpoint.pt").encoder.identity.name == "all-MiniLM-L6-v2"


def test_damaged_checkpoint_is_a_clear_error(tmp_path):
    path = tmp_path / "broken.pt"
    path.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="broken.pt"):
        load_checkpoint(path)


def test_parameters_that_start_at_zero_learn(overfit_run):
    # Under LAMB's trust ratio an update is scaled by the parameter's norm: one that starts at zero
    # (the FiLM layer, LayerNorm biases) would stay at zero; they are trained without it.
    run, config, _ = overfit_run
    trained = load_checkpoint(run / "checkpoint.pt")["weights"]
    zero_start = [name for name, p in ExPerActNet(config.model).named_parameters() if not p.detach().any()]
    assert "policy.film.weight" in zero_start
    # 500 steps here move each of them to at least 0.15 somewhere; with the trust ratio none passed 0.003
    stuck = {name: float(trained[name].abs().max()) for name in zero_start if trained[name].abs().max() < 0.02}
    assert not stuck, stuck


def test_resume_continues_where_a_stopped_run_left_off(demos, encoder, tmp_path):
    config = tiny(20, checkpoint_every=5, log_every=5)
    straight, stopped = tmp_path / "straight", tmp_path / "stopped"
    train(config, demos, straight, progress=False, encoder=encoder)
    train(config, demos, stopped, progress=False, encoder=encoder, stop_at=10)
    assert load_checkpoint(stopped / "checkpoint.pt")["provenance"]["steps"] == 10
    train(config, demos, stopped, resume=True, progress=False, encoder=encoder)
    assert [r["step"] for r in metrics(stopped)] == [5, 10, 15, 20]
    assert metrics(stopped)[-1]["loss"] == pytest.approx(metrics(straight)[-1]["loss"], rel=1e-5)
    with pytest.raises(ValueError, match="another config"):
        train(tiny(30), demos, stopped, resume=True, progress=False, encoder=encoder)
    # a run whose optimizer had one group for every parameter (before make_optimizer) is refused
    state = load_checkpoint(stopped / "checkpoint.pt")
    groups = state["optimizer"]["param_groups"]
    state["optimizer"]["param_groups"] = [{**groups[-1], "params": sorted(i for g in groups for i in g["params"])}]
    save_checkpoint(stopped / "checkpoint.pt", state)
    with pytest.raises(ValueError, match="one LAMB group for every parameter"):
        train(tiny(25, checkpoint_every=5, log_every=5), demos, stopped, resume=True, progress=False, encoder=encoder)


def test_a_run_extended_to_more_steps_records_its_earlier_schedule(demos, encoder, tmp_path):
    short = get_config("tiny:steps=10:checkpoint_every=5:log_every=5:lr_schedule=cosine")
    longer = get_config("tiny:steps=20:checkpoint_every=5:log_every=5:lr_schedule=cosine")
    train(short, demos, tmp_path, progress=False, encoder=encoder)
    assert "extended_from" not in load_checkpoint(tmp_path / "checkpoint.pt")["provenance"]
    train(longer, demos, tmp_path, resume=True, progress=False, encoder=encoder)  # another name, same recipe
    state = load_checkpoint(tmp_path / "checkpoint.pt")
    assert state["provenance"]["steps"] == 20 and state["config"]["name"] == longer.name
    assert state["provenance"]["extended_from"] == [{"config": short.name, "schedule_steps": 10, "until_step": 10}]
    assert [r["step"] for r in metrics(tmp_path)] == [5, 10, 15, 20]
    assert metrics(tmp_path)[2]["lr"] > metrics(tmp_path)[1]["lr"]  # the longer cosine restarts higher
    with pytest.raises(ValueError, match="another config"):  # a different recipe under any name is refused
        train(get_config("tiny:steps=30:checkpoint_every=5:log_every=5"), demos, tmp_path, resume=True,
              progress=False, encoder=encoder)


def test_cosine_schedule_warms_up_then_decays_to_the_floor(demos, encoder, tmp_path):
    config = tiny(20, warmup_steps=5, lr=1e-2, lr_schedule="cosine", min_lr_ratio=0.1, log_every=1)
    train(config, demos, tmp_path, progress=False, encoder=encoder)
    lrs = [row["lr"] for row in metrics(tmp_path)]
    assert lrs[:5] == pytest.approx([2e-3, 4e-3, 6e-3, 8e-3, 1e-2])  # linear warm-up
    assert lrs[5] == pytest.approx(1e-2) and all(a > b for a, b in zip(lrs[5:], lrs[6:]))  # then strictly down
    assert lrs[-1] == pytest.approx(1e-3)  # to lr * min_lr_ratio at the last step
    with pytest.raises(ValueError, match="lr_schedule"):
        tiny(5, lr_schedule="linear")


def test_image_bc_baseline_learns_and_acts(demos, encoder, tmp_path):
    base = tiny(150, multi_language=False, lr=5e-3, batch_size=4, log_every=10, checkpoint_every=150)
    config = replace(base.with_ablation("image_bc"), name="tiny-image_bc")
    assert config.model.policy == "image_bc" and not config.model.use_skill and not config.train.augment
    dataset = DemoDataset(demos, demo_augmentation=False)
    torch.manual_seed(0)
    before = evaluate(ExPerActNet(config.model), dataset, config, encoder)["loss"]["total"]
    train(config, demos, tmp_path, progress=False, encoder=encoder, demo_augmentation=False)
    agent = Agent.load(tmp_path / "checkpoint.pt", encoder=encoder)
    after = evaluate(agent.net, dataset, config, encoder)
    assert after["loss"]["total"] < 0.5 * before and after["codes"] == []
    assert isinstance(agent.net.policy, ImageBCPolicy) and agent.net.skill is None
    with TaskEnv("meat_off_grill", image_size=64) as env:
        observation = env.reset(seed=0)
    action, trace = agent.act(observation, "take the chicken off the grill")
    assert trace.code is None and len(action.position) == 3
    with pytest.raises(ValueError, match="no skill level"):
        agent.act(observation, "take the chicken off the grill", force_code=0)


def test_a_config_variant_trains_and_its_checkpoint_rebuilds_it(demos, encoder, tmp_path):
    config = get_config("tiny:final_conv_kernel=1:steps=4:lr=0.01:augment=false")
    assert config.name == "tiny:final_conv_kernel=1:steps=4:lr=0.01:augment=false"
    assert (config.model.final_conv_kernel, config.train.steps, config.train.lr, config.train.augment) == (1, 4, 0.01, False)
    assert CONFIGS["tiny"].model.final_conv_kernel == 3  # the named config is untouched
    train(config, demos, tmp_path, progress=False, encoder=encoder)
    agent = Agent.load(tmp_path / "checkpoint.pt", encoder=encoder)
    assert agent.config == config and agent.net.policy.final_conv[0].kernel_size == (1, 1, 1)
    for spec, message in [("tiny:no_such_field=1", "no_such_field"), ("tiny:lr=fast", "expected float"),
                          ("tiny:augment=maybe", "expected bool"), ("tiny:final_conv_kernel=2", "final_conv_kernel"),
                          ("tiny:steps", "FIELD=VALUE"), ("huge", "unknown config")]:
        with pytest.raises(ValueError, match=message):
            get_config(spec)


def test_language_norm_standardises_the_training_instructions_and_travels_with_the_checkpoint(
        demos, encoder, tmp_path):
    config = get_config("tiny:language_norm=true:steps=2")
    train(config, demos, tmp_path, progress=False, encoder=encoder)
    agent = Agent.load(tmp_path / "checkpoint.pt", encoder=encoder)
    tokens, mask = encoder.encode(DemoDataset(demos).all_instructions())
    real = ((tokens - agent.net.lang_mean) / agent.net.lang_std)[mask]
    assert torch.allclose(real.mean(0), torch.zeros(384), atol=1e-4)
    live = tokens[mask].std(0) > 1e-6  # MiniLM has a feature these few instructions leave constant
    assert live.sum() > 370 and torch.allclose(real.std(0)[live], torch.ones(int(live.sum())), atol=1e-3)
    raw = tokens[mask]  # without it, what all instructions share dominates every feature
    assert raw.mean(0).abs().mean() > 10 * real.mean(0).abs().mean()
    # resuming keeps the statistics of the first start
    train(replace(config, train=replace(config.train, steps=4)), demos, tmp_path, resume=True, progress=False,
          encoder=encoder)
    resumed = Agent.load(tmp_path / "checkpoint.pt", encoder=encoder)
    assert torch.equal(resumed.net.lang_mean, agent.net.lang_mean)
    with pytest.raises(ValueError, match="language_norm is off"):
        ExPerActNet(CONFIGS["tiny"].model).fit_language_norm(tokens, mask)


def test_a_fine_tune_starts_from_another_runs_weights_and_adds_the_offset_head(demos, encoder, tmp_path):
    source, tuned = tmp_path / "source", tmp_path / "tuned"
    train(tiny(10, log_every=5), demos, source, progress=False, encoder=encoder)
    with_offset = get_config("tiny:steps=10:log_every=5:translation_offset=true:dropout=0.0")
    net = ExPerActNet(with_offset.model)
    made = warm_start(net, source / "checkpoint.pt", encoder)
    assert made["fresh_parameters"] == ["policy.offset_conv.bias", "policy.offset_conv.weight"]
    saved = load_checkpoint(source / "checkpoint.pt")["weights"]
    assert all(torch.equal(value, saved[key]) for key, value in net.state_dict().items() if key in saved)

    train(with_offset, demos, tuned, progress=False, encoder=encoder, init_from=source / "checkpoint.pt")
    state = load_checkpoint(tuned / "checkpoint.pt")
    assert state["provenance"]["steps"] == 10 and state["provenance"]["init_from"]["steps"] == 10
    assert state["provenance"]["init_from"]["config"] == tiny(10).name
    assert "loss_offset" in metrics(tuned)[-1]
    agent = Agent.load(tuned / "checkpoint.pt", encoder=encoder)
    dataset = DemoDataset(demos, demo_augmentation=False)
    result = evaluate(agent.net, dataset, agent.config, encoder)
    assert len(result["position_error"]) == len(dataset) and "offset" in result["loss"]
    with pytest.raises(ValueError, match="do not fit this config"):  # another size is not a fine-tune
        train(get_config("tiny:steps=2:voxel_feature_dim=12"), demos, tmp_path / "other", progress=False,
              encoder=encoder, init_from=source / "checkpoint.pt")


@pytest.fixture(scope="module")
def tower_run(demos, clip, tmp_path_factory):
    """A short run on CLIP's tower features with the standardisation, to fine-tune from."""
    source = tmp_path_factory.mktemp("tower")
    base = clip_tiny(4, language_norm=True)
    train(base, demos, source, progress=False, encoder=clip)
    return source, base


def test_a_fine_tune_may_read_the_same_encoder_elsewhere_and_refits_the_standardisation(demos, tower_run, tmp_path):
    (source, base), tuned = tower_run, tmp_path / "tuned"
    with pytest.warns(UserWarning):
        embedding = ClipTextEncoder(random_seed=0, features="embedding")
    config = replace(base, model=replace(base.model, text_features="embedding"))
    train(config, demos, tuned, progress=False, encoder=embedding, init_from=source / "checkpoint.pt")
    state = load_checkpoint(tuned / "checkpoint.pt")
    assert state["provenance"]["init_from"]["text_features_from"] == "tower"
    assert state["text_encoder"]["features"] == "embedding"
    agent = Agent.load(tuned / "checkpoint.pt")  # loads with the features it was tuned on
    tokens, mask = embedding.encode(DemoDataset(demos).all_instructions())
    real = ((tokens - agent.net.lang_mean) / agent.net.lang_std)[mask]
    assert torch.allclose(real.mean(0), torch.zeros(512), atol=1e-4)  # fitted to the new features
    with pytest.warns(UserWarning):
        other_seed = ClipTextEncoder(random_seed=1, features="embedding")
    with pytest.raises(TextEncoderMismatchError, match="only the place"):
        train(config, demos, tmp_path / "other", progress=False, encoder=other_seed, init_from=source / "checkpoint.pt")


def test_a_tower_agent_widened_onto_both_features_starts_acting_exactly_as_it_was(demos, clip, tower_run,
                                                                                  tmp_path):
    (source, base), tuned = tower_run, tmp_path / "tuned"
    encoder = clip
    with pytest.warns(UserWarning):
        both = ClipTextEncoder(random_seed=0, features="both")
    config = replace(base, model=replace(base.model, text_features="both"))
    assert config.model.language_dim == 1024

    net = ExPerActNet(config.model)
    made = warm_start(net, source / "checkpoint.pt", both)
    assert made["fresh_parameters"] == [] and made["text_features_from"] == "tower"
    assert made["widened_parameters"] == ["lang_mean", "lang_std", "policy.lang_proj.weight", "skill.language.weight"]
    # before any training step its outputs are the tower agent's, whatever the new features are
    net.lang_mean[512:] = 3.0
    agent = Agent.load(source / "checkpoint.pt", encoder=encoder)
    dataset = DemoDataset(demos, demo_augmentation=False)
    voxelizer = Voxelizer(config.model.bounds, config.model.voxel_size)
    indices = list(range(6))
    ours, _ = net.eval()(make_batch(dataset, indices, np.random.default_rng(0), config, both, voxelizer, False)[0])
    theirs, _ = agent.net.eval()(make_batch(dataset, indices, np.random.default_rng(0), base, encoder, voxelizer,
                                            False)[0])
    for head in ("translation", "rotation", "gripper", "collision"):
        assert torch.allclose(ours[head], theirs[head], atol=1e-5), head

    train(config, demos, tuned, progress=False, encoder=both, init_from=source / "checkpoint.pt")
    tuned_agent = Agent.load(tuned / "checkpoint.pt")  # rebuilds the "both" encoder itself
    assert tuned_agent.config.model.text_features == "both"
    assert torch.equal(tuned_agent.net.lang_mean[:512], agent.net.lang_mean)  # the tower's statistics kept
    tokens, mask = both.encode(dataset.all_instructions())
    real = ((tokens - tuned_agent.net.lang_mean) / tuned_agent.net.lang_std)[mask]
    assert torch.allclose(real[:, 512:].mean(0), torch.zeros(512), atol=1e-4)  # the new ones fitted
    assert tuned_agent.net.policy.lang_proj.weight[:, 512:].abs().sum() > 0  # and learned from


def test_a_fine_tune_onto_a_finer_grid_with_the_same_tokens_resamples_the_patch_kernels(demos, clip, tower_run,
                                                                                       tmp_path):
    (source, base), tuned = tower_run, tmp_path / "tuned"
    encoder = clip
    finer = replace(base, model=replace(base.model, voxel_size=40, patch_size=10))  # 4^3 tokens, as 20 / 5
    net = ExPerActNet(finer.model)
    made = warm_start(net, source / "checkpoint.pt", encoder)
    assert made["resampled_parameters"] == ["policy.patchify.0.weight", "policy.upsample.0.weight"]
    assert made["fresh_parameters"] == []
    saved = load_checkpoint(source / "checkpoint.pt")["weights"]
    assert all(torch.equal(value, saved[key]) for key, value in net.state_dict().items()
               if not key.startswith(("policy.patchify.0.weight", "policy.upsample.0.weight")))
    # a feature field constant over each token's cube gives that token about what it gave at 5^3
    coarse = Agent.load(source / "checkpoint.pt", encoder=encoder).net.policy.patchify
    field = torch.randn(1, base.model.voxel_feature_dim, 4, 4, 4)
    ours = net.policy.patchify(field.repeat_interleave(10, 2).repeat_interleave(10, 3).repeat_interleave(10, 4))
    theirs = coarse(field.repeat_interleave(5, 2).repeat_interleave(5, 3).repeat_interleave(5, 4))
    assert (ours - theirs).abs().max() < 0.05 * theirs.abs().max()

    train(replace(finer, train=replace(finer.train, steps=2)), demos, tuned, progress=False, encoder=encoder,
          init_from=source / "checkpoint.pt")
    agent = Agent.load(tuned / "checkpoint.pt", encoder=encoder)
    assert agent.config.model.voxel_size == 40
    assert load_checkpoint(tuned / "checkpoint.pt")["provenance"]["init_from"]["resampled_parameters"]
    with pytest.raises(ValueError, match="do not fit this config"):  # other tokens: not resampled
        warm_start(ExPerActNet(replace(base.model, voxel_size=40, patch_size=5)), source / "checkpoint.pt", encoder)


def test_hover_keyframes_are_learned_as_the_keyframe_below_and_acted_on_raised(demos, encoder, tmp_path):
    # both tasks' experts approach 10 (turn_tap) or 12 cm (meat_off_grill) straight above the grasp,
    # and meat_off_grill's carry ends 12 cm above where the meat is put down
    config = get_config("tiny:steps=10:log_every=5:dropout=0.0:hover_heights=0.1/0.12")
    dataset = DemoDataset(demos, demo_augmentation=False)
    voxelizer = Voxelizer(config.model.bounds, config.model.voxel_size)
    indices = list(range(len(dataset)))
    _, targets = make_batch(dataset, indices, np.random.default_rng(0), config, encoder, voxelizer, augment=False)
    phases = {}
    for i, transition in enumerate(dataset.transitions):
        demo = dataset.demos[transition.demo]
        phase = demo.steps[transition.target]["phase"]
        own = demo.keyframe_action(transition.target).position
        below = demo.keyframe_action(demo.keyframes[transition.timestep + 1]).position if phase in ("approach", "move") else own
        assert int(targets["translation"][i]) == int(translation_index(voxelizer, torch.tensor([below]))[0])
        phases.setdefault(phase, set()).add((demo.task, int(targets["hover"][i])))
    assert phases["approach"] == {("turn_tap", 1), ("meat_off_grill", 2)}
    assert phases["move"] == {("meat_off_grill", 2)}
    assert phases["grasp"] == {("turn_tap", 0), ("meat_off_grill", 0)}

    train(config, demos, tmp_path, progress=False, encoder=encoder)
    assert "loss_hover" in metrics(tmp_path)[-1]
    agent = Agent.load(tmp_path / "checkpoint.pt", encoder=encoder)
    assert agent.config.model.hover_heights == (0.1, 0.12)
    demo = dataset.demos[0]
    agent.reset()
    action, trace = agent.act(demo.observation(0), demo.meta["instructions"][0])
    raised = np.subtract(action.position, trace.translation_top[0]["position"])
    assert np.allclose(raised[:2], 0.0, atol=1e-6) and min(abs(raised[2] - h) for h in (0.0, 0.1, 0.12)) < 1e-6
    assert trace.hover_m == pytest.approx(raised[2], abs=1e-6) and 0 < trace.confidences["hover"] <= 1
    assert len(evaluate(agent.net, dataset, agent.config, encoder)["position_error"]) == len(dataset)


def test_hover_axis_gripper_makes_the_drawers_approach_in_front_of_the_handle_a_hover(encoder, tmp_path):
    # open_drawer's expert approaches 10 cm in front of the handle, the gripper pointing into the
    # cabinet: not straight above anything, but back along its own approach axis
    save_demo(record_demo("open_drawer", 0, image_size=64, frame_every=20), tmp_path / "demos")
    dataset = DemoDataset(tmp_path / "demos", demo_augmentation=False)
    demo, indices = dataset.demos[0], list(range(len(dataset)))
    approach = [i for i, t in enumerate(dataset.transitions) if demo.steps[t.target]["phase"] == "approach"]
    grasp = demo.keyframe_action(demo.keyframes[1]).position
    classes = {}
    for axis in ("up", "gripper"):
        config = get_config(f"tiny:steps=4:dropout=0.0:hover_heights=0.1/0.12:hover_axis={axis}")
        voxelizer = Voxelizer(config.model.bounds, config.model.voxel_size)
        _, targets = make_batch(dataset, indices, np.random.default_rng(0), config, encoder, voxelizer, augment=False)
        classes[axis] = {int(targets["hover"][i]) for i in approach}
        if axis == "gripper":
            assert {int(targets["translation"][i]) for i in approach} == {
                int(translation_index(voxelizer, torch.tensor([grasp]))[0])}  # the heatmap learns the handle
    assert approach and classes == {"up": {0}, "gripper": {1}}
    with pytest.raises(ValueError, match="hover_axis"):
        get_config("tiny:hover_heights=0.1:hover_axis=sideways")

    train(config, tmp_path / "demos", tmp_path / "run", progress=False, encoder=encoder)
    agent = Agent.load(tmp_path / "run" / "checkpoint.pt", encoder=encoder)
    assert agent.config.model.hover_axis == "gripper"
    torch.nn.init.zeros_(agent.net.policy.hover_head.weight)
    with torch.no_grad():  # make it sure of the 12 cm class, to see where the agent puts a hover
        agent.net.policy.hover_head.bias.copy_(torch.tensor([0.0, 0.0, 50.0]))
    action, trace = agent.act(demo.observation(0), demo.meta["instructions"][0])
    moved = np.subtract(action.position, trace.translation_top[0]["position"])
    fingers = Rotation.from_quat(action.quaternion).apply((0.0, 0.0, 1.0))
    assert trace.hover_m == pytest.approx(0.12) and np.allclose(moved, -0.12 * fingers, atol=1e-5)
