"""The `experact` command line for the simulator: tasks, collect, and its errors."""

import json
import os
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from tests.support.cli import EXPERACT


def run(*args, check=True):
    result = subprocess.run([EXPERACT, *args], capture_output=True, text=True, timeout=600)
    if check:
        assert result.returncode == 0, result.stderr
    return result


def test_tasks_json_lists_all_eight_with_templates():
    rows = json.loads(run("tasks", "--json").stdout)
    assert [r["name"] for r in rows] == [
        "open_drawer",
        "meat_off_grill",
        "slide_block_to_color_target",
        "turn_tap",
        "close_jar",
        "stack_blocks",
        "light_bulb_in",
        "push_buttons",
    ]
    counts = {r["name"]: r["variations"] for r in rows}
    assert counts == {
        "open_drawer": 3,
        "meat_off_grill": 2,
        "slide_block_to_color_target": 4,
        "turn_tap": 2,
        "close_jar": 20,
        "stack_blocks": 60,
        "light_bulb_in": 20,
        "push_buttons": 50,
    }
    assert all(r["templates"] for r in rows)


def test_collect_writes_episodes_and_resumes(tmp_path):
    out = tmp_path / "demos"
    first = json.loads(
        run(
            "collect",
            "--tasks",
            "meat_off_grill",
            "--demos",
            "2",
            "--out",
            str(out),
            "--workers",
            "2",
            "--frame-every",
            "50",
            "--json",
        ).stdout
    )
    assert first["collected"] == 2 and first["failed"] == []
    episodes = sorted(p.name for p in (out / "meat_off_grill").iterdir())
    assert episodes == ["seed_000000", "seed_000001"]
    stamp = os.path.getmtime(out / "meat_off_grill" / "seed_000000" / "episode.json")
    # A damaged episode is re-recorded, a complete one is kept.
    (out / "meat_off_grill" / "seed_000001" / "episode.json").unlink()
    second = json.loads(
        run(
            "collect",
            "--tasks",
            "meat_off_grill",
            "--demos",
            "2",
            "--out",
            str(out),
            "--frame-every",
            "50",
            "--json",
        ).stdout
    )
    assert second["skipped_existing"] == 1 and second["collected"] == 1
    assert os.path.getmtime(out / "meat_off_grill" / "seed_000000" / "episode.json") == stamp


@pytest.mark.parametrize(
    "args, message",
    [
        (("collect", "--tasks", "open_the_fridge", "--out", "unused"), "unknown task 'open_the_fridge'"),
        (("collect", "--tasks", " , ", "--out", "unused"), "no task named"),
        (("collect", "--demos", "0", "--out", "unused"), "demos"),
        (("bench", "sim", "--tasks", "nope"), "unknown task"),
        (("collect", "--tasks", "turn_tap", "--variation", "2", "--out", "unused"), "variations 0..1, got 2"),
        (("collect", "--first", "9999", "--demos", "2", "--out", "unused"), "must lie within 0..9999"),
    ],
)
def test_bad_input_is_a_clear_error_and_writes_nothing(tmp_path, args, message):
    result = subprocess.run([EXPERACT, *args], capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert result.returncode != 0
    assert message in result.stderr
    assert not (tmp_path / "unused").exists()


def test_collect_from_a_first_index_gives_held_out_seeds(tmp_path):
    out = tmp_path / "val"
    result = json.loads(
        run(
            "collect",
            "--tasks",
            "turn_tap",
            "--demos",
            "2",
            "--first",
            "10",
            "--out",
            str(out),
            "--workers",
            "1",
            "--frame-every",
            "50",
            "--json",
        ).stdout
    )
    assert [(e["index"], e["seed"]) for e in result["episodes"]] == [(10, 10), (11, 11)]
    assert sorted(p.name for p in (out / "turn_tap").iterdir()) == ["seed_000010", "seed_000011"]


def test_collect_refuses_a_file_as_output(tmp_path):
    target = tmp_path / "a_file"
    target.write_text("keep me")
    result = run("collect", "--tasks", "meat_off_grill", "--demos", "1", "--out", str(target), check=False)
    assert result.returncode != 0 and "not a directory" in result.stderr
    assert target.read_text() == "keep me"


def test_collect_partners_record_the_same_scene_with_another_variation(tmp_path):
    from model.dataset import DemoDataset
    from sim.demo import load_demo

    out = tmp_path / "paired"
    args = (
        "collect",
        "--tasks",
        "open_drawer,close_jar",
        "--demos",
        "1",
        "--partners",
        "2",
        "--out",
        str(out),
        "--workers",
        "1",
        "--image-size",
        "32",
        "--frame-every",
        "50",
        "--json",
    )
    first = json.loads(run(*args).stdout)
    assert first["collected"] == 2 and first["partners"] == 3  # two drawers, one jar
    drawers = out / "open_drawer"
    own = load_demo(drawers / "seed_000000", frames=False).meta
    partners = sorted(p for p in drawers.iterdir() if p.name != "seed_000000")
    assert len(partners) == 2 and all(p.name.startswith("seed_000000_v") for p in partners)
    metas = [load_demo(p, frames=False).meta for p in partners]
    # the other two drawers of the same cabinet: same seed and scene, another instruction and target
    assert sorted(m["variation"] for m in metas) == sorted({0, 1, 2} - {own["variation"]})
    for meta in metas:
        assert meta["seed"] == own["seed"] and meta["partner_of"] == own["variation"]
        assert meta["steps"][0]["bodies"] == own["steps"][0]["bodies"]
        assert meta["instructions"][0] != own["instructions"][0]
        assert meta["waypoints"][0]["action"]["position"] != own["waypoints"][0]["action"]["position"]
    # the jars: the variation's colour paints the first jar; the partner names the other one
    jar = load_demo(out / "close_jar" / "seed_000000", frames=False).meta
    jar_partners = [p for p in (out / "close_jar").iterdir() if p.name != "seed_000000"]
    assert len(jar_partners) == 1
    other = load_demo(jar_partners[0], frames=False).meta
    assert other["seed"] == jar["seed"] and other["partner_of"] == jar["variation"] != other["variation"]
    assert other["layout_variation"] == jar["variation"] == jar["layout_variation"]
    assert other["steps"][0]["bodies"] == jar["steps"][0]["bodies"]  # the same scene
    assert other["waypoints"][-1]["action"]["position"] != jar["waypoints"][-1]["action"]["position"]
    assert len(DemoDataset(out, tasks=["open_drawer"]).demos) == 3
    dataset = DemoDataset(out)

    # decision_fraction: samples drawn from the inputs the agent acts from (the start, a keyframe)
    def starts(transition):
        return transition.step == ([0] + dataset.demos[transition.demo].keyframes)[transition.timestep]

    uniform = [dataset.transitions[i] for i in dataset.sample_indices(np.random.default_rng(0), 200)]
    assert not all(t.decision for t in uniform)  # demo augmentation's in-between inputs are there too
    assert all(t.decision == starts(t) for t in uniform)
    decisions = [dataset.transitions[i] for i in dataset.sample_indices(np.random.default_rng(0), 200, 1.0)]
    assert all(t.decision and starts(t) for t in decisions)
    refused = run(
        "train",
        "--config",
        "tiny:decision_fraction=1.5",
        "--data",
        str(out),
        "--out",
        str(tmp_path / "refused"),
        check=False,
    )
    assert refused.returncode != 0 and "decision_fraction must be in [0, 1]" in refused.stderr
    assert not (tmp_path / "refused").exists()

    removed = run(
        "train",
        "--config",
        "tiny:arrived_radius=0.05",
        "--data",
        str(out),
        "--out",
        str(tmp_path / "refused"),
        check=False,
    )  # measured and left off: no longer a field
    assert removed.returncode != 0 and "must be FIELD=VALUE with a field" in removed.stderr

    stamp = os.path.getmtime(partners[0] / "episode.json")
    again = json.loads(run(*args).stdout)  # resumable: nothing re-recorded
    assert again["collected"] == 0 and again["skipped_existing"] == 2 and again["partners"] == 3
    assert os.path.getmtime(partners[0] / "episode.json") == stamp
    assert jar_partners[0].is_dir()


def test_collect_records_a_corrupt_demo_again_and_clears_what_a_killed_writer_left(tmp_path):
    from sim.demo import load_demo

    out = tmp_path / "demos"
    args = (
        "collect",
        "--tasks",
        "turn_tap",
        "--demos",
        "2",
        "--out",
        str(out),
        "--workers",
        "1",
        "--image-size",
        "32",
        "--frame-every",
        "50",
        "--json",
    )
    run(*args)
    frames = out / "turn_tap" / "seed_000001" / "frames.npz"
    data = bytearray(frames.read_bytes())
    data[len(data) // 2] ^= 0xFF  # one flipped byte: the checksum no longer matches
    frames.write_bytes(bytes(data))
    leftover = out / "turn_tap" / ".seed_000000.abc123.tmp"
    leftover.mkdir()
    (leftover / "frames.npz").write_bytes(b"half a write")
    again = json.loads(run(*args).stdout)
    assert again["collected"] == 1 and again["skipped_existing"] == 1
    load_demo(out / "turn_tap" / "seed_000001")  # whole again
    assert not leftover.exists()


def test_killing_collect_takes_its_workers_with_it(tmp_path):
    out = tmp_path / "demos"
    collect = subprocess.Popen(
        [
            EXPERACT,
            "collect",
            "--tasks",
            "stack_blocks",
            "--demos",
            "8",
            "--out",
            str(out),
            "--workers",
            "2",
            "--image-size",
            "32",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + 120
    workers: list[int] = []
    while len(workers) < 2 and time.monotonic() < deadline:
        time.sleep(0.5)
        workers = children(collect.pid)
    assert len(workers) >= 2, "the pool never started"
    collect.kill()  # kill -9: the parent cannot stop its pool
    collect.wait()
    deadline = time.monotonic() + 30
    while any(alive(pid) for pid in workers) and time.monotonic() < deadline:
        time.sleep(0.5)
    assert not any(alive(pid) for pid in workers), "orphaned workers kept recording"


def children(pid: int) -> list[int]:
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                found.append(int(entry.name))
    return found


def alive(pid: int) -> bool:
    """Running, as opposed to gone or a zombie waiting for its reaper."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state not in ("Z", "X")


def test_train_says_in_one_line_what_is_wrong_with_its_data(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    nothing = run(
        "train", "--data", str(empty), "--out", str(tmp_path / "run"), "--config", "tiny", check=False
    )
    assert (
        nothing.returncode != 0 and "no demos under" in nothing.stderr and "Traceback" not in nothing.stderr
    )
    out = tmp_path / "demos"
    run(
        "collect",
        "--tasks",
        "turn_tap",
        "--demos",
        "1",
        "--out",
        str(out),
        "--workers",
        "1",
        "--image-size",
        "64",
        "--frame-every",
        "50",
    )
    frames = out / "turn_tap" / "seed_000000" / "frames.npz"
    frames.write_bytes(frames.read_bytes()[:1000])
    corrupt = run(
        "train", "--data", str(out), "--out", str(tmp_path / "run2"), "--config", "tiny", check=False
    )
    assert (
        corrupt.returncode != 0
        and "checksum mismatch" in corrupt.stderr
        and "Traceback" not in corrupt.stderr
    )


def test_two_collects_on_one_folder_write_each_demo_once(tmp_path):
    from sim.demo import load_demo

    out = tmp_path / "demos"
    command = [
        EXPERACT,
        "collect",
        "--tasks",
        "turn_tap",
        "--demos",
        "3",
        "--out",
        str(out),
        "--workers",
        "1",
        "--image-size",
        "32",
        "--frame-every",
        "50",
        "--json",
    ]
    runs = [
        subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)
    ]
    reports = []
    for run_ in runs:
        stdout, stderr = run_.communicate(timeout=600)
        assert run_.returncode == 0, stderr
        reports.append(json.loads(stdout))
    # each index recorded by one of the two; the other found it complete
    assert sum(r["collected"] for r in reports) == 3 and sum(r["skipped_existing"] for r in reports) == 3
    assert sorted(p.name for p in (out / "turn_tap").iterdir()) == [
        "seed_000000",
        "seed_000001",
        "seed_000002",
    ]
    for path in (out / "turn_tap").iterdir():
        load_demo(path)  # whole: checksums match
