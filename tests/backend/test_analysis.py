"""`experact analyze`: the metrics themselves, and the command on a trained tiny agent."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from backend.analysis import chance, nmi, purity, word_stability

EXPERACT = str(Path(sys.executable).parent / "experact")


def test_nmi_and_purity_are_one_for_a_code_that_is_the_phase_and_near_chance_when_shuffled():
    rng = np.random.default_rng(0)
    phases = list(rng.choice(["approach", "grasp", "lift", "place", "release"], size=2000))
    names = {"approach": 7, "grasp": 3, "lift": 11, "place": 0, "release": 5}
    codes = [names[p] for p in phases]  # the code *is* the phase, under other names
    assert abs(nmi(codes, phases) - 1.0) < 1e-9 and purity(codes, phases) == 1.0
    shuffled = list(rng.permutation(codes))
    assert nmi(shuffled, phases) < 0.01
    assert chance(nmi, codes, phases) < 0.01
    assert abs(chance(purity, codes, phases) - max(phases.count(p) for p in names) / len(phases)) < 0.03


def test_word_stability_matches_codes_one_to_one():
    a = {0: ["drawer", "open", "top"], 1: ["tap", "turn", "left"]}
    b = {5: ["tap", "turn", "right"], 9: ["drawer", "open", "top"]}
    result = word_stability(a, b)
    assert {(p["code_a"], p["code_b"]) for p in result["pairs"]} == {(0, 9), (1, 5)}
    assert result["mean_overlap"] == (1.0 + 0.5) / 2


def test_analyze_runs_end_to_end_on_a_trained_tiny_agent(tmp_path):
    from sim.demo import record_demo, save_demo

    data = tmp_path / "demos"
    for task in ("meat_off_grill", "turn_tap"):
        save_demo(record_demo(task, 0, image_size=64, frame_every=20), data)
    run = tmp_path / "run"
    trained = subprocess.run([EXPERACT, "train", "--config", "tiny", "--data", str(data), "--out", str(run),
                              "--steps", "20", "--json"], capture_output=True, text=True, timeout=600)
    assert trained.returncode == 0, trained.stderr
    out = tmp_path / "analysis"
    result = subprocess.run([EXPERACT, "analyze", "--checkpoint", str(run / "checkpoint.pt"), "--data", str(data),
                             "--compare", str(run / "checkpoint.pt"), "--out", str(out)],
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    report = json.loads((out / "analysis.json").read_text())
    assert report["transitions"] > 4 and 1 <= report["codes_in_use"] <= 8
    assert set(report["alignment"]) == {"task", "variation", "phase"}
    assert report["alignment"]["task"]["classes"] == 2 and report["alignment"]["phase"]["classes"] >= 3
    assert 0.0 <= report["alignment"]["phase"]["nmi"] <= 1.0
    assert report["stability"]["mean_overlap"] == 1.0  # a run against itself
    for name in ("code_x_phase.png", "code_x_task.png"):
        assert (out / name).read_bytes()[:4] == b"\x89PNG"
    assert "NMI (shuffled)" in result.stdout
    bad = subprocess.run([EXPERACT, "analyze", "--checkpoint", str(tmp_path / "none.pt"), "--data", str(data)],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "no such checkpoint" in bad.stderr
