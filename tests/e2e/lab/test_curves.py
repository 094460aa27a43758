"""`experact curves`: training runs side by side, the last of a repeated step kept."""

import json
from pathlib import Path


def write_log(run: Path, rows: list[dict]) -> Path:
    run.mkdir(parents=True, exist_ok=True)
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return run


def row(step, loss, seconds):
    return {"step": step, "loss": loss, "loss_translation": loss / 2, "seconds": seconds}


def test_curves_plot_runs_side_by_side_and_keep_the_last_of_repeated_steps(tmp_path, experact):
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
