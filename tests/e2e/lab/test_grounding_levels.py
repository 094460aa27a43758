"""`experact bench grounding` and `bench text` end to end, and their refusals."""

import json
import subprocess

from tests.support.cli import EXPERACT


def run(*args):
    result = subprocess.run([EXPERACT, *args], capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    return result


def test_bench_grounding_collects_trains_and_scores_held_out_layouts(tmp_path):
    out = tmp_path / "grounding"
    args = (
        "bench",
        "grounding",
        "--config",
        "tiny",
        "--levels",
        "direct,relational",
        "--demos",
        "3",
        "--steps",
        "4",
        "--episodes",
        "3",
        "--training-layouts",
        "2",
        "--out",
        str(out),
        "--json",
    )
    reports = json.loads(run(*args).stdout)
    report, relational = reports["direct"], reports["relational"]
    assert report["episodes"] == 3 and 0.0 <= report["accuracy"] <= 1.0 and report["median_error_m"] > 0
    # a relational choice is scored twice: the named block and pairing, and the named block alone
    assert relational["chose_named"] <= relational["chose_named_block"] <= 1.0
    assert "chose_named_block" not in report
    # the training layouts scored too, with the same fields, apart from the held-out ones
    assert report["training"]["episodes"] == 2 and set(report["training"]) <= set(report)
    assert report["text_encoder"] == "all-MiniLM-L6-v2" and report["seconds"] > 0
    assert len(list((out / "direct" / "demos" / "reach_named_block").iterdir())) == 3
    assert (out / "direct" / "run" / "checkpoint.pt").is_file()
    again = json.loads(run(*args).stdout)["direct"]  # resumed: nothing recollected or retrained
    assert again["accuracy"] == report["accuracy"] and again["collect_seconds"] < report["collect_seconds"]
    bad = subprocess.run(
        [EXPERACT, "bench", "grounding", "--levels", "sideways"], capture_output=True, text=True
    )
    assert bad.returncode == 2 and "--levels" in bad.stderr


def test_bench_text_tells_an_encoder_that_reads_words_from_one_that_reads_sentences():
    report = json.loads(run("bench", "text", "--encoders", "minilm,clip-random", "--json").stdout)
    minilm, random_tower = report["minilm"]["kinds"], report["clip-random"]["kinds"]
    assert set(minilm) == {"colour", "drawer", "number", "side", "object"}
    for cells in (*minilm.values(), *random_tower.values()):
        assert {"same_word_cos", "other_word_cos", "nearest_neighbour_accuracy"} <= set(cells)
    # MiniLM keeps a colour the same across phrasings; the random tower's colour follows the phrasing
    assert minilm["colour"]["same_word_cos"] > minilm["colour"]["other_word_cos"] + 0.5
    assert random_tower["colour"]["same_word_cos"] < random_tower["colour"]["other_word_cos"]
    assert report["minilm"]["identity"]["weights_sha256"]
    bad = subprocess.run([EXPERACT, "bench", "text", "--encoders", "bert"], capture_output=True, text=True)
    assert bad.returncode == 2 and "--encoders" in bad.stderr
