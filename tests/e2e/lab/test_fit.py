"""`experact fit`: does a checkpoint fit its training demos (loss per head, translation error per task and phase)?"""

import json

import numpy as np
import pytest


def test_fit_measures_every_keyframe_transition_per_task(tmp_path, experact):
    from sim.demo import load_demo, record_demo, save_demo

    data = tmp_path / "demos"
    path = save_demo(record_demo("turn_tap", 0, image_size=64, frame_every=20), data)
    second = save_demo(record_demo("turn_tap", 1, image_size=64, frame_every=20), data)
    run = tmp_path / "run"
    trained = experact("train", "--config", "tiny", "--data", str(data), "--out", str(run), "--steps", "3")
    assert trained.returncode == 0, trained.stderr
    result = experact("fit", "--checkpoint", str(run / "checkpoint.pt"), "--data", str(data), "--json")
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    demos = [load_demo(path), load_demo(second)]
    keyframes = sum(len(d.keyframes) for d in demos)
    row = report["tasks"]["turn_tap"]
    assert row["transitions"] == report["translation_error"]["transitions"] == keyframes
    assert 0 <= row["within_2cm"] <= row["within_5cm"] <= 1 and row["median_m"] >= 0
    assert set(report["loss"]) == {"translation", "rotation", "gripper", "collision", "total"}
    # per phase of the target keyframe: the expert's phases, which together hold every transition
    demo = demos[0]
    expected = {demo.steps[k]["phase"] for k in demo.keyframes}
    assert set(row["phases"]) == expected and len(expected) > 1
    assert sum(p["transitions"] for p in row["phases"].values()) == keyframes
    # the scene-blind guess: with two demos, each target guessed as the mean of the other demo's in its phase
    phase = demo.steps[demo.keyframes[0]]["phase"]
    first, other = (
        [np.asarray(d.keyframe_action(k).position) for k in d.keyframes if d.steps[k]["phase"] == phase]
        for d in demos
    )
    errors = [np.linalg.norm(p - np.mean(other, axis=0)) for p in first] + [
        np.linalg.norm(p - np.mean(first, axis=0)) for p in other
    ]
    assert row["phases"][phase]["guess_median_m"] == pytest.approx(np.median(errors), abs=1e-4)
    # stays put: counted over the transitions whose target is over 5 cm from the gripper at the input
    for name, values in row["phases"].items():
        moves = sum(
            np.linalg.norm(np.subtract(d.keyframe_action(k).position, d.steps[s]["gripper_pose"][:3])) > 0.05
            for d in demos
            for s, k in zip([0, *d.keyframes[:-1]], d.keyframes)
            if d.steps[k]["phase"] == name
        )
        assert values["moves"] == moves
        assert (values["stays_put"] is None) == (moves == 0) and 0 <= values["stayed"] <= moves
        assert moves == 0 or values["stays_put"] == pytest.approx(values["stayed"] / moves, abs=1e-3)
    assert any(values["moves"] for values in row["phases"].values())
    table = experact("fit", "--checkpoint", str(run / "checkpoint.pt"), "--data", str(data))
    assert table.returncode == 0 and "| turn_tap | " in table.stdout and "| **all** |" in table.stdout
    assert all(f"| turn_tap | {phase} | " in table.stdout for phase in expected)
    assert "mean-target guess" in table.stdout and "| stays put |" in table.stdout
    # the position error, against the demo's own position, as the agent reads the heatmap
    local = json.loads(
        experact(
            "fit",
            "--checkpoint",
            str(run / "checkpoint.pt"),
            "--data",
            str(data),
            "--readout",
            "local_mean",
            "--json",
        ).stdout
    )
    assert report["decoding"]["readout"] == "argmax" and local["decoding"]["readout"] == "local_mean"
    assert (
        local["position_error"]["transitions"] == keyframes
        and local["translation_error"] == report["translation_error"]
    )
    voxel_diagonal = 3**0.5 / 20  # tiny: 20 voxels over the 1 m cube; the local mean stays near its voxel
    assert abs(local["position_error"]["median_m"] - report["position_error"]["median_m"]) <= voxel_diagonal
    shifted = json.loads(
        experact(
            "fit",
            "--checkpoint",
            str(run / "checkpoint.pt"),
            "--data",
            str(data),
            "--readout",
            "shift_press",
            "--json",
        ).stdout
    )  # presses: a second pass, half a voxel over
    assert (
        shifted["decoding"]["readout"] == "shift_press"
        and shifted["position_error"]["transitions"] == keyframes
    )
    assert (
        shifted["translation_error"] == report["translation_error"]
    )  # the plain heatmap's best voxel, as before
    assert abs(shifted["position_error"]["median_m"] - report["position_error"]["median_m"]) <= voxel_diagonal
    bad = experact(
        "fit", "--checkpoint", str(run / "checkpoint.pt"), "--data", str(data), "--readout", "mode"
    )
    assert bad.returncode == 2 and "unknown --readout" in bad.stderr

    missing = experact("fit", "--checkpoint", str(tmp_path / "none.pt"), "--data", str(data))
    assert missing.returncode == 2 and "none.pt" in missing.stderr
    not_demos = experact("fit", "--checkpoint", str(run / "checkpoint.pt"), "--data", str(tmp_path / "nope"))
    assert not_demos.returncode == 2 and "not a directory" in not_demos.stderr
    other = tmp_path / "other"  # demos rendered at another size than the agent takes
    save_demo(record_demo("turn_tap", 1, image_size=32, frame_every=40), other)
    wrong_size = experact("fit", "--checkpoint", str(run / "checkpoint.pt"), "--data", str(other))
    assert wrong_size.returncode == 2 and "size [32]" in wrong_size.stderr
