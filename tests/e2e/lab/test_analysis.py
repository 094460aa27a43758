"""`experact analyze` on a trained tiny agent, and its refusals."""

from __future__ import annotations

import json
import subprocess

import pytest

from tests.support.cli import EXPERACT


def test_analyze_runs_end_to_end_on_a_trained_tiny_agent(tmp_path):
    from sim.demo import record_demo, save_demo

    data = tmp_path / "demos"
    for task in ("meat_off_grill", "turn_tap"):
        save_demo(record_demo(task, 0, image_size=64, frame_every=20), data)
    run = tmp_path / "run"
    trained = subprocess.run(
        [
            EXPERACT,
            "train",
            "--config",
            "tiny",
            "--data",
            str(data),
            "--out",
            str(run),
            "--steps",
            "20",
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert trained.returncode == 0, trained.stderr
    out = tmp_path / "analysis"
    result = subprocess.run(
        [
            EXPERACT,
            "analyze",
            "--checkpoint",
            str(run / "checkpoint.pt"),
            "--data",
            str(data),
            "--compare",
            str(run / "checkpoint.pt"),
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stderr
    report = json.loads((out / "analysis.json").read_text())
    assert report["transitions"] > 4 and 1 <= report["codes_in_use"] <= 8
    assert set(report["alignment"]) == {"task", "variation", "phase", "step"}
    assert set(report["baselines"]) == {
        "phase_given_step_cmi",
        "phase_given_step_cmi_chance",
        "word_information",
        "word_information_task_shuffled",
    }
    assert report["verdict"] and "Verdict:" in result.stdout
    for key, label in (("nmi_code_step", "step"), ("nmi_code_phase", "phase"), ("nmi_code_task", "task")):
        assert report[key] == {
            "value": report["alignment"][label]["nmi"],
            "shuffled": report["alignment"][label]["nmi_chance"],
        }
    assert report["cmi_code_phase_given_step"] == {
        "value": report["baselines"]["phase_given_step_cmi"],
        "shuffled": report["baselines"]["phase_given_step_cmi_chance"],
    }
    assert report["alignment"]["task"]["classes"] == 2 and report["alignment"]["phase"]["classes"] >= 3
    assert 0.0 <= report["alignment"]["phase"]["nmi"] <= 1.0
    assert report["stability"]["mean_overlap"] == 1.0  # a run against itself: the same words, the same codes
    assert report["stability"]["nmi_between_runs"]["value"] == pytest.approx(1.0)
    assert (
        report["stability"]["nmi_between_runs"]["shuffled"]
        <= report["stability"]["nmi_between_runs"]["value"]
    )
    for name in ("code_x_phase.png", "code_x_task.png"):
        assert (out / name).read_bytes()[:4] == b"\x89PNG"
    assert "NMI (shuffled)" in result.stdout
    bad = subprocess.run(
        [EXPERACT, "analyze", "--checkpoint", str(tmp_path / "none.pt"), "--data", str(data)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode == 2 and "no such checkpoint" in bad.stderr
