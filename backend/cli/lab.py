"""Looking inside an agent: `experact analyze`, `fit`, `replay`, `words`, `curves`, `compare`, `efficiency`."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import typer

from backend.cli import app
from backend.cli.common import JSON_HELP, checkpoint_or_fail, decoding_or_fail, fail, tasks_or_fail
from sim.files import write_atomic


@app.command()
def analyze(
    checkpoint: Path = typer.Option(..., help="A checkpoint with a skill level."),
    data: Path = typer.Option(
        ..., help="Demos to read the codes on (the simulator's task, variation, phase labels)."
    ),
    compare: Path = typer.Option(
        None,
        help="A second checkpoint (another training seed): how alike the two runs "
        "code the same transitions (NMI) and how stable the code-to-word mapping is.",
    ),
    out: Path = typer.Option(
        Path("runs/analysis"), help="Folder for analysis.json, analysis.md and the heatmaps."
    ),
    as_json: bool = typer.Option(False, "--json", help=JSON_HELP),
) -> None:
    """Skill codes measured: usage and perplexity; NMI and purity of code vs task, variation and
    expert phase beside a shuffled-code chance baseline; code x phase and code x task heatmaps."""
    from backend.lab.analysis import analyze as run_analyze
    from backend.lab.analysis import to_markdown
    from model.checkpoint import CheckpointError
    from model.text import TextEncoderMismatchError

    if not data.is_dir():
        fail(f"--data {data} is not a directory of demos")
    try:
        report = run_analyze(checkpoint, data, out, compare=compare)
    except (CheckpointError, TextEncoderMismatchError, ValueError, FileNotFoundError) as exc:
        fail(str(exc))
    write_analysis(report, out)
    print(json.dumps(report, indent=2) if as_json else to_markdown(report))


def write_analysis(report: dict, out: Path) -> None:
    """analysis.json and analysis.md beside the heatmaps `analyze` drew: what the Skills page serves."""
    from backend.lab.analysis import to_markdown

    write_atomic(out / "analysis.json", json.dumps(report, indent=2))
    write_atomic(out / "analysis.md", to_markdown(report) + "\n")


@app.command()
def fit(
    checkpoint: Path = typer.Option(..., help="A checkpoint from `experact train` (or an exported one)."),
    data: Path = typer.Option(
        ...,
        help="Demos to measure on: the training demos (does it fit them?) or held-out "
        "ones, e.g. `collect --first 10` (does it generalise?).",
    ),
    tasks: str = typer.Option("all", help="'all' or comma-separated task names."),
    readout: str = typer.Option(
        None,
        help="How the position error reads the heatmap: argmax, local_mean or "
        "shift_press (as `experact eval --readout`); default: the checkpoint's own.",
    ),
    grasp_axis: float = typer.Option(
        None,
        min=0.0,
        help="The grasp-axis prior (as `experact eval --grasp-axis`); default: the checkpoint's own.",
    ),
    as_json: bool = typer.Option(False, "--json", help=JSON_HELP),
) -> None:
    """Does the agent fit its training demos? Loss per head and translation error (median,
    within 2 and 5 cm) on every keyframe transition, per task and per expert phase of the target (approach, grasp...),
    beside a scene-blind guess and how often it stays put where it should move: no augmentation, first phrasing."""
    checkpoint_or_fail(checkpoint)  # the cheap checks first: the imports below take seconds
    if not data.is_dir():
        fail(f"--data {data} is not a directory of demos")
    decoding_or_fail(readout=readout, grasp_axis=grasp_axis)
    from backend.evaluation.card import checkpoint_identity
    from backend.lab.fit import fit as run_fit
    from backend.lab.fit import to_markdown
    from model.checkpoint import CheckpointError
    from model.text import TextEncoderMismatchError

    try:
        decoding = decoding_or_fail(
            checkpoint_identity(checkpoint)["decoding"], readout=readout, grasp_axis=grasp_axis
        )
        report = run_fit(
            checkpoint, data, tasks=None if tasks == "all" else tasks_or_fail(tasks), decoding=decoding
        )
    except (CheckpointError, TextEncoderMismatchError, ValueError, FileNotFoundError) as exc:
        fail(str(exc))
    print(json.dumps(report, indent=2) if as_json else to_markdown(report))


@app.command()
def replay(
    episodes: Path = typer.Argument(
        ..., help="An episode log: `experact eval`'s episodes.jsonl (or its folder)."
    ),
    tasks: str = typer.Option("all", help="'all' or comma-separated task names: replay only these."),
    seed: list[int] = typer.Option(None, help="Replay only the episode(s) with this seed (repeatable)."),
    steps: bool = typer.Option(
        True, "--steps/--summary", help="Print every step of every episode, or the per-task summary alone."
    ),
    as_json: bool = typer.Option(False, "--json", help=JSON_HELP),
) -> None:
    """What logged episodes did in the scene: each is stepped again in the simulator from its seed
    (deterministic; no cameras), and per step it says which body the action went nearest and which
    body (and link) the gripper holds after it; per task, the first body held. Says where a replay
    does not reproduce the logged outcome."""
    from tqdm import tqdm

    from backend.lab import replay as replaying

    try:
        rows = replaying.load_episodes(episodes)
    except (FileNotFoundError, ValueError) as exc:
        fail(str(exc))
    if tasks != "all":
        chosen = set(tasks_or_fail(tasks))
        rows = [row for row in rows if row["task"] in chosen]
    if seed:
        seeds = set(seed)
        rows = [row for row in rows if int(row["seed"]) in seeds]
    if not rows:
        fail(f"{episodes}: no episode of the tasks and seeds asked for")
    replayed = replaying.replay(
        rows, progress=lambda items, desc: tqdm(items, desc=desc, unit="episode", file=sys.stderr)
    )
    if as_json:
        print(json.dumps({"summary": replaying.summary(replayed), "episodes": replayed}, indent=2))
        return
    print(replaying.to_markdown(replayed, show_steps=steps))


@app.command()
def words(
    checkpoint: Path = typer.Option(..., help="A checkpoint from `experact train` (or an exported one)."),
    tasks: str = typer.Option("all", help="'all' or comma-separated task names."),
    layouts: int = typer.Option(10, min=1, help="Held-out layouts per task (the evaluation's first seeds)."),
    first_seed: int = typer.Option(
        None,
        min=0,
        help="Probe the layouts from this seed on instead: 0 gives the training demos' "
        "layouts (demo i has seed i). Default: the held-out evaluation seeds.",
    ),
    expert_steps: int = typer.Option(
        0,
        min=0,
        help="Probe a later decision: execute the scripted expert's first K waypoints (the agent "
        "acting on each observation before them) and probe the observation after them. 1 asks about the "
        "grasp, where the named object must be picked out; 0 (default) the first observation, mostly an approach.",
    ),
    as_json: bool = typer.Option(False, "--json", help=JSON_HELP),
) -> None:
    """Do the instruction's words reach the agent? On each task's first observation of held-out
    layouts (or after the expert's first K waypoints), every word is dropped and every word of a
    kind (colour, number, drawer position, side, meat) swapped for another, and the instruction of
    another target in the same scene named (the other jar of the two): how often the skill code
    changes, how far the action moves, and whether it moves toward the expert's new target."""
    names = tasks_or_fail(tasks)  # the cheap checks first: the imports below take seconds
    checkpoint_or_fail(checkpoint)
    from backend.lab.words import EVAL_SEED_BASE, grounding, to_markdown
    from model.checkpoint import CheckpointError
    from model.text import TextEncoderMismatchError

    try:
        report = grounding(
            checkpoint,
            names,
            layouts,
            EVAL_SEED_BASE if first_seed is None else first_seed,
            progress=not as_json,
            expert_steps=expert_steps,
        )
    except (CheckpointError, TextEncoderMismatchError, ValueError, FileNotFoundError) as exc:
        fail(str(exc))
    print(json.dumps(report, indent=2) if as_json else to_markdown(report))


@app.command()
def curves(
    runs: list[Path] = typer.Argument(
        ..., help="Run folders written by `experact train` (their metrics.jsonl)."
    ),
    out: Path = typer.Option(Path("runs/curves.png"), help="Where to write the plot (PNG)."),
    window: int = typer.Option(20, min=1, help="Rolling mean over this many log rows."),
    as_json: bool = typer.Option(False, "--json", help=JSON_HELP),
) -> None:
    """Training runs side by side: translation loss against steps and against wall-clock hours
    (a plot), and per run its steps, seconds per step and final losses."""
    from backend.lab import curves as training_curves

    try:
        logs = {run: training_curves.load_metrics(run) for run in runs}  # each log read once
        summaries = [training_curves.summarize(run, rows) for run, rows in logs.items()]
        written = training_curves.plot({run.name: rows for run, rows in logs.items()}, out, window=window)
    except (FileNotFoundError, ValueError) as exc:
        fail(str(exc))
    except KeyError as exc:
        fail(f"a metrics row lacks {exc}: not a log written by `experact train`")
    if as_json:
        print(json.dumps({"runs": summaries, "plot": str(written)}, indent=2))
        return
    for row in summaries:
        print(
            f"{row['run']}: {row['steps']} steps in {row['seconds']:.0f} s ({row['seconds_per_step']:.2f} s/step); "
            f"loss {row['final_loss']:.2f}, translation {row['final_translation_loss']:.2f} "
            f"(mean of steps {row['tail_steps'][0]}-{row['tail_steps'][1]})"
        )
    print(f"plot: {written}")


@app.command()
def compare(
    evaluations: list[Path] = typer.Argument(
        ...,
        help="Folders written by `experact eval` (or their results.json), or episode logs (.jsonl), such as a shipped agent's eval_episodes.jsonl.",
    ),
    label: list[str] = typer.Option(
        None, help="A name per evaluation, in order (default: the folder's name)."
    ),
    paper: str = typer.Option(
        None,
        help="Add a row of the paper's Table 1: obs_only, obs_skill, obs_lang, peract, "
        "single_lang or multi_lang.",
    ),
    out: Path = typer.Option(Path("runs/compare.png"), help="Where to write the grouped bar chart (PNG)."),
    as_json: bool = typer.Option(False, "--json", help=JSON_HELP),
) -> None:
    """Evaluations side by side: success per task with 95% intervals (a table and a grouped bar
    chart), optionally beside a row of the paper's Table 1; says whether they share seeds, and
    where they do and their episode logs are there, compares each with the first episode by
    episode (wins, losses, sign test)."""
    from backend.lab import compare as comparing

    labels = list(label or [])
    if labels and len(labels) != len(evaluations):
        fail(f"give one --label per evaluation: {len(labels)} labels for {len(evaluations)} evaluations")
    labels = labels or [
        (path.parent if path.suffix in (".json", ".jsonl") else path).name for path in evaluations
    ]
    if len(set(labels)) != len(labels):
        fail(f"the evaluations need distinct names, got {labels}: give --label for each")
    try:
        comparison = comparing.compare(
            {name: comparing.load_results(path) for name, path in zip(labels, evaluations)},
            paper_row=paper,
            episodes={name: comparing.load_episodes(path) for name, path in zip(labels, evaluations)},
        )
    except (FileNotFoundError, ValueError) as exc:
        fail(str(exc))
    written = comparing.plot(comparison, out)
    if as_json:
        print(json.dumps({**comparison, "plot": str(written)}, indent=2))
        return
    print(comparing.to_markdown(comparison))
    print(f"plot: {written}")


@app.command()
def efficiency(
    run: list[str] = typer.Option(
        ...,
        help="LABEL=FOLDER: a design's training run with its snapshots "
        "(`experact train --snapshot-minutes`); repeat for each design.",
    ),
    minutes: str = typer.Option(
        "20,60,180", help="The snapshots to evaluate: minutes of training, comma-separated."
    ),
    episodes: int = typer.Option(10, min=1, help="Episodes per task on the selection seeds, per snapshot."),
    collisions: str = typer.Option(
        "ignored",
        help="The collision rule: ignored (the authors' agent, the paper's "
        "figures) or predicted (the agent's own flag).",
    ),
    tasks: str = typer.Option("all", help="'all' or comma-separated task names."),
    workers: int = typer.Option(2, min=1, help="Parallel episodes."),
    out: Path = typer.Option(Path("runs/efficiency"), help="Folder for efficiency.json, .md and .png."),
    as_json: bool = typer.Option(False, "--json", help=JSON_HELP),
) -> None:
    """Which bottom level learns most per CPU-hour: each design's snapshots after given minutes of
    training evaluated on the selection seeds (kept beside each snapshot and reused), success
    against training minutes with 95% intervals (a table and a plot)."""
    from backend.evaluation import rollout as ev
    from backend.lab import efficiency as curve

    runs = {}
    for item in run:
        label, sep, folder = item.partition("=")
        if not sep or not label or not Path(folder).is_dir():
            fail(f"--run {item!r}: expected LABEL=FOLDER with an existing run folder")
        runs[label] = Path(folder)
    try:
        marks = [float(m) for m in minutes.split(",") if m.strip()]
    except ValueError:
        fail(f"--minutes {minutes!r}: expected minutes separated by commas")
    if collisions not in ev.COLLISION_RULES:
        fail(f"unknown --collisions {collisions!r}; choose from {', '.join(ev.COLLISION_RULES)}")
    names = tasks_or_fail(tasks)
    report = curve.curve(
        runs,
        marks,
        names,
        episodes,
        collisions,
        workers=workers,
        progress=not as_json,
        log=(lambda m: print(m, file=sys.stderr)) if as_json else print,
    )
    out.mkdir(parents=True, exist_ok=True)
    write_atomic(out / "efficiency.json", json.dumps(report, indent=2) + "\n")
    markdown = curve.to_markdown(report)
    write_atomic(out / "efficiency.md", markdown + "\n")
    written = curve.plot(report, out / "efficiency.png")
    if as_json:
        print(json.dumps({**report, "plot": str(written)}, indent=2))
        return
    print(markdown)
    print(f"plot: {written}")
