"""The code-analysis metrics themselves (backend/lab/analysis.py)."""

from __future__ import annotations

import numpy as np

from backend.lab.analysis import baselines, chance, conditional_mi, nmi, purity, verdict, word_stability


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


def clock_rows(rng, code_of):
    """Episodes whose phases follow their steps loosely; `code_of(step, phase, task)` gives the code."""
    rows = []
    for episode in range(120):
        task = ["open_drawer", "turn_tap"][episode % 2]
        for step in range(4):
            phase = ["approach", "grasp", "lift", "place"][step] if rng.random() < 0.7 else "grasp"
            rows.append(
                {
                    "code": code_of(step, phase, task),
                    "phase": phase,
                    "step": step,
                    "task": task,
                    "instruction": f"{task.replace('_', ' ')} {'left' if rng.random() < 0.5 else 'top'}",
                }
            )
    return rows


def test_a_code_that_counts_steps_is_called_a_clock_and_one_that_reads_the_phase_is_not():
    rng = np.random.default_rng(0)
    clock = clock_rows(rng, lambda step, phase, task: step)
    extra = baselines(clock)
    # beyond the step index a clock says nothing about the phase: as much as codes shuffled within steps
    assert extra["phase_given_step_cmi"] < 1e-9 and extra["phase_given_step_cmi_chance"] < 1e-9
    alignment = {
        label: {"nmi": nmi([r["code"] for r in clock], [r[label] for r in clock])}
        for label in ("phase", "step")
    }
    assert alignment["step"]["nmi"] == 1.0 and alignment["phase"]["nmi"] < 1.0
    assert verdict(alignment, extra).startswith("codes here follow the step index more than the phase")

    reader = clock_rows(rng, lambda step, phase, task: ["approach", "grasp", "lift", "place"].index(phase))
    extra = baselines(reader)
    assert extra["phase_given_step_cmi"] > 0.2 > extra["phase_given_step_cmi_chance"]
    assert (
        conditional_mi([r["code"] for r in reader], [r["phase"] for r in reader], [r["step"] for r in reader])
        == extra["phase_given_step_cmi"]
    )
    alignment = {
        label: {"nmi": nmi([r["code"] for r in reader], [r[label] for r in reader])}
        for label in ("phase", "step")
    }
    assert verdict(alignment, extra).startswith("codes say something about the phase beyond the step index")

    # mostly a clock, with one phase told apart at the last step: both halves are said
    mostly_clock = clock_rows(rng, lambda step, phase, task: step + 4 * (phase == "grasp" and step == 3))
    extra = baselines(mostly_clock)
    alignment = {
        label: {"nmi": nmi([r["code"] for r in mostly_clock], [r[label] for r in mostly_clock])}
        for label in ("phase", "step")
    }
    assert alignment["step"]["nmi"] > alignment["phase"]["nmi"]
    assert verdict(alignment, extra).startswith(
        "codes here follow the step index more than the phase (a clock), "
        "though they say something about the phase beyond it"
    )


def test_words_that_only_name_the_task_carry_nothing_beyond_it():
    rng = np.random.default_rng(1)
    by_task = clock_rows(rng, lambda step, phase, task: ["open_drawer", "turn_tap"].index(task))
    extra = baselines(by_task)
    assert abs(extra["word_information"] - extra["word_information_task_shuffled"]) < 1e-6
    by_word = [{**row, "code": int("left" in row["instruction"])} for row in by_task]
    extra = baselines(by_word)
    assert extra["word_information"] > 2 * extra["word_information_task_shuffled"]


def test_word_stability_matches_codes_one_to_one():
    a = {0: ["drawer", "open", "top"], 1: ["tap", "turn", "left"]}
    b = {5: ["tap", "turn", "right"], 9: ["drawer", "open", "top"]}
    result = word_stability(a, b)
    assert {(p["code_a"], p["code_b"]) for p in result["pairs"]} == {(0, 9), (1, 5)}
    assert result["mean_overlap"] == (1.0 + 0.5) / 2
