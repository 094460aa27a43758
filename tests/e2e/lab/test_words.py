"""`experact words`: which instruction words move an agent's action, and where the expert goes."""

import json


def test_words_finds_no_word_moves_an_agent_without_language_and_knows_where_the_expert_goes(
    tmp_path, experact
):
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
