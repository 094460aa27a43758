"""`experact recipe`: an agent from nothing by one command, resumable after a kill at any stage."""

import hashlib
import json
import os
import signal
import subprocess
import time

import pytest

from tests.support.cli import EXPERACT


def test_the_tiny_recipe_runs_end_to_end_and_resumes_after_a_kill(tmp_path):
    out, ship = tmp_path / "recipe", tmp_path / "shipped"
    command = [EXPERACT, "recipe", "tiny", "--out", str(out), "--json"]
    # killed hard in the middle of its second training stage, then run again to the end
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 300
    while not (out / "tune" / "checkpoint.pt").exists():
        assert process.poll() is None and time.monotonic() < deadline, (
            "the recipe ended before its second stage"
        )
        time.sleep(0.2)
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    assert not (out / "agent" / "card.json").exists()
    finished = subprocess.run([*command, "--ship", str(ship)], capture_output=True, text=True, timeout=900)
    assert finished.returncode == 0, finished.stderr
    card = json.loads(finished.stdout)

    assert (
        card["training_steps"] == 25 and card["init_from"]["steps"] == 20
    )  # the tune started from the train
    assert card["text_encoder"]["name"] == "all-MiniLM-L6-v2" and card["text_encoder"]["weights_sha256"]
    assert card["recipe"]["chosen_decoding"] in card["recipe"]["decoding_candidates"]
    seconds = card["recipe"]["wall_seconds"]  # every stage over both invocations
    assert {"collect", "train", "tune", "choose", "report", "total"} <= set(seconds)
    assert seconds["total"] == pytest.approx(sum(v for k, v in seconds.items() if k != "total"), abs=0.5)
    for part in ("selection", "report"):
        assert set(card[part]) >= {"mean", "per_task", "seeds"} and 0.0 <= card[part]["mean"] <= 1.0
    assert card["selection"]["seeds"]["meat_off_grill"].startswith("1000000")
    assert card["report"]["seeds"]["meat_off_grill"].startswith("3000000")
    assert card["report"]["paraphrases"]["phrasings"] == "paraphrases"
    assert sorted(p.name for p in ship.iterdir()) == [
        "README.md",
        "analysis",
        "card.json",
        "checkpoint.pt",
        "eval_episodes.jsonl",
    ]
    assert json.loads((ship / "card.json").read_text()) == card
    page = (ship / "README.md").read_text()  # the model card a person reads, from the card's own figures
    assert f"**{card['report']['mean']:.1%}**" in page and card["sha256"][:12] in page
    assert "meat_off_grill" in page and "paper (Ex-PerAct multi lang)" in page
    analysis = json.loads(
        (ship / "analysis" / "analysis.json").read_text()
    )  # what the Skills page shows beside it
    assert analysis["transitions"] > 0 and analysis["codes_in_use"] >= 1
    assert {"nmi_code_step", "nmi_code_phase", "cmi_code_phase_given_step"} <= set(analysis)
    assert (
        analysis["checkpoint"].endswith("checkpoint.pt")
        and (ship / "analysis" / "code_x_phase.png").is_file()
    )
    assert analysis["checkpoint_sha256"] == hashlib.sha256((ship / "checkpoint.pt").read_bytes()).hexdigest()

    # run again: every stage's output is there, nothing is redone (not even the export, which the
    # reports are tied to by its hash), the card is the same
    exported = (out / "agent" / "checkpoint.pt").read_bytes()
    reported = (out / "report-templates.json").stat().st_mtime_ns
    analysed = (out / "agent" / "analysis" / "analysis.json").stat().st_mtime_ns
    again = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr
    assert json.loads(again.stdout)["report"] == card["report"]
    assert (out / "agent" / "checkpoint.pt").read_bytes() == exported
    assert (out / "report-templates.json").stat().st_mtime_ns == reported
    assert (
        out / "agent" / "analysis" / "analysis.json"
    ).stat().st_mtime_ns == analysed  # the same agent's codes
    bad = subprocess.run([EXPERACT, "recipe", "huge"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "unknown recipe" in bad.stderr
