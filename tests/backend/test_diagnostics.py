"""`experact fit` (does a checkpoint fit its training demos?) and `experact curves` (runs side by side)."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.e2e

EXPERACT = str(Path(sys.executable).parent / "experact")


def experact(*args, timeout=300):
    return subprocess.run([EXPERACT, *args], capture_output=True, text=True, timeout=timeout)


def test_fit_measures_every_keyframe_transition_per_task(tmp_path):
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


def write_log(run: Path, rows: list[dict]) -> Path:
    run.mkdir(parents=True, exist_ok=True)
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return run


def row(step, loss, seconds):
    return {"step": step, "loss": loss, "loss_translation": loss / 2, "seconds": seconds}


def test_curves_plot_runs_side_by_side_and_keep_the_last_of_repeated_steps(tmp_path):
    fast = write_log(tmp_path / "fast", [row(s, 10.0 - s / 10, s * 0.5) for s in range(10, 110, 10)])
    # killed after step 30 and resumed from the step-20 checkpoint: step 30 is logged twice
    slow = write_log(
        tmp_path / "slow",
        [row(10, 10.0, 1.0), row(20, 9.0, 2.0), row(30, 99.0, 3.0), row(30, 8.0, 3.1), row(40, 7.0, 4.0)],
    )
    plot = tmp_path / "plots" / "curves.png"
    result = experact("curves", str(fast), str(slow), "--out", str(plot), "--window", "2", "--json")
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    by_run = {Path(r["run"]).name: r for r in report["runs"]}
    assert by_run["fast"]["steps"] == 100 and by_run["fast"]["seconds_per_step"] == 0.5
    assert by_run["slow"]["final_loss"] == 7.0 and by_run["slow"]["final_translation_loss"] == 3.5
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    empty = write_log(tmp_path / "empty", [])
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "metrics.jsonl").write_text('{"step": 1}\nnot json\n')
    for folder, message in [(tmp_path / "absent", "not found"), (empty, "empty"), (broken, "line 2")]:
        refused = experact("curves", str(folder), "--out", str(tmp_path / "x.png"), timeout=120)
        assert refused.returncode == 2 and message in refused.stderr, refused.stderr
    assert not (tmp_path / "x.png").exists()


def test_words_finds_no_word_moves_an_agent_without_language_and_knows_where_the_expert_goes(tmp_path):
    from sim.demo import record_demo, save_demo

    data = tmp_path / "demos"
    save_demo(record_demo("turn_tap", 0, image_size=64, frame_every=20), data)
    runs = {}
    for ablation in ("obs_only", "multi_lang"):
        runs[ablation] = tmp_path / ablation
        trained = experact(
            "train",
            "--config",
            "tiny",
            "--ablation",
            ablation,
            "--data",
            str(data),
            "--out",
            str(runs[ablation]),
            "--steps",
            "2",
        )
        assert trained.returncode == 0, trained.stderr
    reports = {}
    for ablation, run in runs.items():
        result = experact(
            "words",
            "--checkpoint",
            str(run / "checkpoint.pt"),
            "--tasks",
            "turn_tap",
            "--layouts",
            "2",
            "--json",
        )
        assert result.returncode == 0, result.stderr
        reports[ablation] = json.loads(result.stdout)["tasks"]["turn_tap"]
    blind = reports["obs_only"]
    assert set(blind["instructions"]) <= {"turn left tap", "turn right tap"}
    assert set(blind["changes"]) == {"side swapped", "side dropped", "other word dropped"}
    for change in blind["changes"].values():  # no language, no skill level: nothing a word does reaches it
        assert change["max_move_m"] == 0 and change["code_changed"] == 0 and change["gripper_flipped"] == 0
    swapped = blind["changes"]["side swapped"]
    assert swapped["variants"] == 2 and swapped["expert_known"] == 2
    assert 0.1 < swapped["expert_move_m"] < 0.4  # the other tap of the same layout
    assert swapped["toward_new_target"] == 0  # an agent blind to the word never comes nearer the other tap
    assert blind["changes"]["side dropped"]["expert_move_m"] is None
    # the language agent sees the same variants (one per changed word, per layout)
    assert {k: v["variants"] for k, v in reports["multi_lang"]["changes"].items()} == {
        k: v["variants"] for k, v in blind["changes"].items()
    }

    table = experact(
        "words",
        "--checkpoint",
        str(runs["obs_only"] / "checkpoint.pt"),
        "--tasks",
        "turn_tap",
        "--layouts",
        "1",
    )
    assert table.returncode == 0 and "| turn_tap | side swapped | 1 |" in table.stdout
    training = experact(
        "words",
        "--checkpoint",
        str(runs["obs_only"] / "checkpoint.pt"),
        "--tasks",
        "turn_tap",
        "--layouts",
        "1",
        "--first-seed",
        "0",
        "--json",
    )  # the training demo's own layout
    assert training.returncode == 0 and json.loads(training.stdout)["seeds"] == "0..0"
    # a later decision: after the expert's approach the agent is asked for the grasp of the named tap
    later = experact(
        "words",
        "--checkpoint",
        str(runs["obs_only"] / "checkpoint.pt"),
        "--tasks",
        "turn_tap",
        "--layouts",
        "2",
        "--expert-steps",
        "1",
        "--json",
    )
    assert later.returncode == 0, later.stderr
    later = json.loads(later.stdout)
    assert later["expert_steps"] == 1
    grasp = later["tasks"]["turn_tap"]["changes"]["side swapped"]
    assert (
        grasp["expert_known"] == 2 and 0.1 < grasp["expert_move_m"] < 0.4 and grasp["toward_new_target"] == 0
    )
    assert grasp["max_move_m"] == 0
    # the jars, after the lid's pick-up (approach, grasp, lift): a colour swap names a jar not on the
    # table, the layout's partner the other jar, where the expert now carries the lid instead
    jars = experact(
        "words",
        "--checkpoint",
        str(runs["obs_only"] / "checkpoint.pt"),
        "--tasks",
        "close_jar",
        "--layouts",
        "1",
        "--expert-steps",
        "3",
        "--json",
    )
    assert jars.returncode == 0, jars.stderr
    jars = json.loads(jars.stdout)["tasks"]["close_jar"]["changes"]
    assert jars["colour swapped"]["expert_known"] == 0
    partner = jars["partner named"]
    assert partner["variants"] == 1 and partner["expert_known"] == 1 and partner["toward_new_target"] == 0
    assert partner["expert_move_m"] > 0.06 and partner["max_move_m"] == 0  # another jar; a blind agent stays
    negative = experact(
        "words",
        "--checkpoint",
        str(runs["obs_only"] / "checkpoint.pt"),
        "--tasks",
        "turn_tap",
        "--expert-steps",
        "-1",
    )
    assert negative.returncode == 2 and "expert-steps" in negative.stderr
    missing = experact("words", "--checkpoint", str(tmp_path / "none.pt"), "--tasks", "turn_tap")
    assert missing.returncode == 2 and "none.pt" in missing.stderr
    unknown = experact("words", "--checkpoint", str(runs["obs_only"] / "checkpoint.pt"), "--tasks", "fridge")
    assert unknown.returncode == 2 and "unknown task" in unknown.stderr
