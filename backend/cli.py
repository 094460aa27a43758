"""The `experact` command line. Thin: each command parses, validates, calls the library, prints."""

from __future__ import annotations

import json
import os
import socket
import sys
import time
from pathlib import Path

import typer

app = typer.Typer(
    help="Ex-PerAct workbench: the PyBullet task suite, demos, training, closed-loop evaluation, "
         "and (as it lands) the dashboard.",
    no_args_is_help=True,
    add_completion=False,
)
bench_app = typer.Typer(help="The project's benchmarks (run on demand; they print figures, not pass/fail).",
                        no_args_is_help=True)
app.add_typer(bench_app, name="bench")

JSON_HELP = "Print a machine-readable JSON result instead of the human-readable one."


def _fail(message: str, code: int = 2) -> None:
    typer.secho(f"error: {message}", fg=typer.colors.RED, err=True)
    raise typer.Exit(code)


def _checkpoint_or_fail(path: Path, flag: str | None = None) -> None:
    """Refuse a checkpoint path that is not a file, before any slow import."""
    if not path.is_file():
        _fail(f"{flag + ' ' if flag else ''}{path}: no such checkpoint")


def _readout_or_fail(readout: str) -> None:
    from model.config import READOUTS

    if readout not in READOUTS:
        _fail(f"unknown --readout {readout!r}; choose from {', '.join(READOUTS)}")


def _grasp_axis_or_fail(grasp_axis: float) -> None:
    from model.config import check_grasp_axis

    try:  # typer's min= lets inf through
        check_grasp_axis(grasp_axis, "--grasp-axis")
    except ValueError as exc:
        _fail(str(exc))


def _tasks_or_fail(spec: str) -> list[str]:
    from sim.tasks import UnknownTaskError, parse_tasks

    try:
        return parse_tasks(spec)
    except UnknownTaskError as exc:
        _fail(str(exc))


@app.command()
def tasks(as_json: bool = typer.Option(False, "--json", help=JSON_HELP)) -> None:
    """List the tasks, their variation counts and instruction templates."""
    from sim.tasks import TASK_NAMES, get_task

    rows = []
    for name in TASK_NAMES:
        task = get_task(name)
        rows.append({"name": name, "variations": task.variation_count(), "templates": list(task.templates)})
    if as_json:
        print(json.dumps(rows, indent=2))
        return
    for row in rows:
        typer.secho(f"{row['name']}  ({row['variations']} variations)", bold=True)
        for template in row["templates"]:
            print(f"    {template}")


@app.command()
def collect(
    tasks: str = typer.Option("all", help="'all' or comma-separated task names."),
    demos: int = typer.Option(10, min=1, help="Demos per task."),
    first: int = typer.Option(0, min=0, help="Index (= seed) of each task's first demo: e.g. --first 10 for "
                                             "held-out demos of a model trained on the default 10."),
    out: Path = typer.Option(..., help="Dataset root; one folder per episode is written under it."),
    workers: int = typer.Option(2, min=1, help="Parallel simulator processes."),
    image_size: int = typer.Option(128, min=16, max=512, help="Camera resolution (square)."),
    frame_every: int = typer.Option(10, min=1, help="Also render every k-th step (keyframes always)."),
    variation: int = typer.Option(None, help="Use this variation for every demo (default: each seed draws one)."),
    partners: int = typer.Option(0, min=0, help="Also record each layout with up to this many other variations "
                                                "that leave its scene unchanged (the other drawers of the same "
                                                "cabinet): demos that differ only in the instruction."),
    as_json: bool = typer.Option(False, "--json", help=JSON_HELP),
) -> None:
    """Record scripted-expert demos (resumable: complete episodes already under OUT are kept)."""
    from sim.collect import check_indices
    from sim.collect import collect as run_collect
    from sim.tasks import get_task

    names = _tasks_or_fail(tasks)
    try:
        check_indices(first, demos)
    except ValueError as exc:
        _fail(f"--first/--demos: {exc}")
    if variation is not None:
        for name in names:
            try:
                get_task(name).check_variation(variation)
            except ValueError as exc:
                _fail(str(exc))
    if out.exists() and not out.is_dir():
        _fail(f"--out {out} exists and is not a directory")
    results = run_collect(names, demos, str(out), workers=workers, image_size=image_size,
                          frame_every=frame_every, progress=not as_json, variation=variation, first=first,
                          partners=partners)
    failed = [r for r in results if r.path is None]
    summary = {
        "out": str(out),
        "collected": sum(1 for r in results if r.path and not r.skipped),
        "skipped_existing": sum(1 for r in results if r.skipped),
        "failed": [{"task": r.task, "index": r.index, "error": r.error} for r in failed],
        "episodes": [{"task": r.task, "index": r.index, "seed": r.seed, "path": r.path, "attempts": r.attempts,
                      "partners": r.partners or []} for r in results if r.path],
        "partners": sum(len(r.partners or []) for r in results),
    }
    if as_json:
        print(json.dumps(summary, indent=2))
    else:
        print(f"{summary['collected']} collected, {summary['skipped_existing']} already there, "
              f"{len(failed)} failed, under {out}")
        if partners:
            with_partners = sum(1 for r in results if r.partners)
            print(f"{summary['partners']} layout partners (same scene, another variation) for {with_partners} of "
                  f"{len(results)} layouts")
        for row in summary["failed"]:
            typer.secho(f"  {row['task']} #{row['index']}: {row['error']}", fg=typer.colors.RED, err=True)
    if failed:
        raise typer.Exit(1)


@app.command()
def train(
    config: str = typer.Option("cpu", help="Configuration: cpu (the CPU default), paper, or tiny (smoke tests); "
                                             "fields may be changed, e.g. cpu:final_conv_kernel=1:lr=0.01."),
    data: Path = typer.Option(..., help="Dataset root written by `experact collect`."),
    out: Path = typer.Option(..., help="Run folder: checkpoint.pt and metrics.jsonl are written here."),
    ablation: str = typer.Option("multi_lang", help="Table 1 row: obs_only, obs_skill, obs_lang, single_lang, image_bc, "
                                                    "multi_lang."),
    steps: int = typer.Option(None, min=1, help="Training steps (default: the config's)."),
    tasks: str = typer.Option("all", help="'all' or comma-separated task names to train on."),
    resume: bool = typer.Option(False, "--resume", help="Continue from OUT/checkpoint.pt after a stop, or extend a "
                                "finished run to more steps (the same recipe; its provenance keeps the earlier schedule)."),
    init_from: Path = typer.Option(None, help="Fine-tune: start from this checkpoint's weights (parts the config "
                                              "adds, such as translation_offset, start fresh) with a new optimizer "
                                              "and schedule; the provenance records it. The config may read the "
                                              "text encoder elsewhere (text_features=embedding): the language "
                                              "standardisation is then fitted again."),
    as_json: bool = typer.Option(False, "--json", help=JSON_HELP),
) -> None:
    """Train an agent configuration on demos (progress bar, metrics log, periodic checkpoints).

    Under `torchrun --nproc-per-node N` it trains data-parallel (gloo on CPUs, one process each).
    """
    from model.checkpoint import CheckpointError
    from model.config import get_config
    from model.train import train as run_train
    from sim.demo import DemoError
    from model.train import with_steps

    try:
        base = get_config(config)
        chosen = with_steps(base.with_ablation(ablation), steps)
    except ValueError as exc:
        _fail(str(exc))
    if not data.is_dir():
        _fail(f"--data {data} is not a directory of demos")
    names = None if tasks == "all" else _tasks_or_fail(tasks)
    if (out / "checkpoint.pt").exists() and not resume:
        _fail(f"{out / 'checkpoint.pt'} exists: pass --resume to continue it, or choose another --out")
    if init_from is not None:
        _checkpoint_or_fail(init_from, "--init-from")
    try:
        result = run_train(chosen, data, out, resume=resume, progress=not as_json, tasks=names, init_from=init_from)
    except (FileNotFoundError, ValueError, CheckpointError, DemoError) as exc:
        _fail(str(exc))
    if as_json:
        print(json.dumps(result, indent=2))
    else:
        print(f"trained {chosen.name} for {result['steps']} steps in {result['train_seconds']:.0f} s: "
              f"{result['checkpoint']}")


@app.command("eval")
def evaluate(
    checkpoint: Path = typer.Option(None, help="A checkpoint from `experact train`."),
    agent: str = typer.Option(None, help="Instead of a checkpoint: 'oracle' (the scripted expert) or 'random'."),
    tasks: str = typer.Option("all", help="'all' or comma-separated task names."),
    episodes: int = typer.Option(25, min=1, help="Episodes per task, on held-out seeds (--seed-set)."),
    seed_set: str = typer.Option("selection", help="Which held-out seeds (sim/seeds.py): 'selection' "
                                 "(1,000,000..: every choice is made here), 'report' (3,000,000..: the figure "
                                 "reported, evaluated once at the end), 'live' (2,000,000..)."),
    first_seed: int = typer.Option(
        None, min=0, help="Each task's episodes on seeds from this one on instead of --seed-set's. Seeds "
        "below 1,000,000 may be training layouts (demo i has seed i)."),
    max_steps: int = typer.Option(25, min=1, help="Keyframe actions per episode before it counts as failed."),
    workers: int = typer.Option(2, min=1, help="Parallel simulator processes."),
    multi_lang: bool = typer.Option(False, "--multi-lang", help="A random phrasing per episode (else the first)."),
    phrasings: str = typer.Option("templates", help="The instructions given: 'templates' (the tasks' own, "
                                  "as in training) or 'paraphrases' (each task's phrasings that no template has)."),
    out: Path = typer.Option(Path("runs/eval"), help="Folder for results.md/.csv/.json, success.png, episodes.jsonl."),
    json_path: Path = typer.Option(None, "--json", help="Also write the machine-readable result to this file."),
    force_code: int = typer.Option(None, min=0, help="Intervention: force this skill code at every step."),
    ban_code: list[int] = typer.Option(None, help="Intervention: never use this code (the nearest allowed one "
                                                  "replaces it); repeat for several."),
    db: str = typer.Option(None, envvar="EXPERACT_DB_URL",
                           help="Also log every episode and step to this database (SQLAlchemy URL), so the "
                                "dashboard's word clouds include the rollouts."),
    expert_phases: bool = typer.Option(False, "--expert-phases",
                                       help="Label every step with the expert phase it matches (the nearest "
                                            "waypoint of the scripted expert from the same layout, within 5 cm, "
                                            "same gripper state); runs the expert once per episode. Without it "
                                            "only step 0 is labelled."),
    readout: str = typer.Option(None, help="With --checkpoint: how the action's position is read from the "
                                           "heatmap: argmax (the best voxel's centre, PerAct), local_mean "
                                           "(the probability-weighted mean of the centres around it), "
                                           "shift_mean (the same on a grid twice as fine, from a second pass "
                                           "over the scene shifted by half a voxel) or shift_press "
                                           "(shift_mean where a gripper closed on nothing stays closed: "
                                           "presses and pushes; local_mean elsewhere); default: "
                                           "the checkpoint's own (`experact export --readout`; argmax when it "
                                           "names none)."),
    no_op_radius: float = typer.Option(0.0, min=0.0, help="With --checkpoint: when the decoded action would leave the "
                                                         "arm where it is (moves less than this many metres, turns "
                                                         "less than 10 degrees, keeps the gripper state), act on the "
                                                         "heatmap's best voxel farther than this instead; 0 is off "
                                                         "(PerAct's readout). The expert never moves less than 7 cm "
                                                         "without turning or using the gripper."),
    grasp_axis: float = typer.Option(None, min=0.0, help=(
        "With --checkpoint: on a grasp step (the gripper open, the action closing it) read the heatmap "
        "under a prior that the grasp lies on the approach's axis ahead of the gripper, as every grasp "
        "of the expert's demos does: each voxel's log-probability less (its distance from that axis)^2 "
        "/ (2 x this^2), voxels 2 cm behind to 20 cm ahead; 0 is off (PerAct's); default: the "
        "checkpoint's own (`experact export --grasp-axis`; off when it names none).")),
    discretize: str = typer.Option(None, help="With --agent oracle: snap the expert's actions to this "
                                              "configuration's voxel centres and rotation bins (cpu, paper, "
                                              "cpu:voxel_size=48), the ceiling that action representation puts "
                                              "on any agent of it."),
) -> None:
    """Closed-loop evaluation: success per task with 95% intervals and failures by reason."""
    from backend import evaluation as ev

    from sim.seeds import SEED_SETS

    if (checkpoint is None) == (agent is None):
        _fail("give either --checkpoint PATH or --agent oracle|random")
    if seed_set not in SEED_SETS:
        _fail(f"unknown --seed-set {seed_set!r}; choose from {', '.join(SEED_SETS)}")
    if phrasings not in ev.PHRASINGS:
        _fail(f"unknown --phrasings {phrasings!r}; choose from {', '.join(ev.PHRASINGS)}")
    if agent is not None and agent not in ("oracle", "random"):
        _fail(f"unknown --agent {agent!r}; use oracle or random")
    if readout is not None:
        _readout_or_fail(readout)
        if checkpoint is None:
            _fail("--readout reads a checkpoint's heatmap: use it with --checkpoint")
    if no_op_radius and checkpoint is None:
        _fail("--no-op-radius changes how a checkpoint's actions are decoded: use it with --checkpoint")
    if grasp_axis is not None:
        _grasp_axis_or_fail(grasp_axis)
        if checkpoint is None:
            _fail("--grasp-axis changes how a checkpoint's grasps are decoded: use it with --checkpoint")
    if discretize is not None:
        if agent != "oracle":
            _fail("--discretize snaps the scripted expert's actions: use it with --agent oracle")
        from model.config import get_config

        try:
            get_config(discretize)
        except ValueError as exc:
            _fail(str(exc))
    names = _tasks_or_fail(tasks)
    identity, image_size = {}, 128
    if checkpoint is not None:
        from model.checkpoint import CheckpointError

        try:
            identity = ev.checkpoint_identity(checkpoint)
        except CheckpointError as exc:
            _fail(str(exc))
        image_size = identity["image_size"]
        readout = readout or identity["readout"]
        grasp_axis = identity["grasp_axis"] if grasp_axis is None else grasp_axis
    bans = tuple(ban_code or ())
    if (force_code is not None or bans) and checkpoint is None:
        _fail("--force-code and --ban-code are interventions on a checkpoint's skill codes")
    if force_code is not None and bans:
        _fail("give --force-code or --ban-code, not both")
    if checkpoint is not None:
        state_codes = identity.get("codebook_size", 0)
        out_of_range = [c for c in (*bans, *([force_code] if force_code is not None else [])) if c >= state_codes]
        if out_of_range:
            _fail(f"skill codes {out_of_range} out of range: the checkpoint has codes 0..{state_codes - 1}"
                  if state_codes else "this checkpoint has no skill level: there are no codes to force or ban")
    spec = (ev.AgentSpec("checkpoint", path=str(checkpoint), force_code=force_code, ban_codes=bans, readout=readout,
                            no_op_radius=no_op_radius, grasp_axis=grasp_axis)
            if checkpoint
            else ev.AgentSpec(agent, discretize=discretize))
    store = None
    if db is not None:
        from db import DatabaseError, Store

        try:
            store = Store(db)  # opened first: a bad URL fails before an hour of evaluation
        except DatabaseError as exc:
            _fail(str(exc))
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    results = ev.evaluate(spec, names, episodes=episodes, max_steps=max_steps, workers=workers,
                          multi_language=multi_lang, image_size=image_size, log_path=out / "episodes.jsonl",
                          expert_phases=expert_phases, phrasings=phrasings,
                          seed_base=SEED_SETS[seed_set] if first_seed is None else first_seed)
    summary = {**ev.summarize(results, spec, identity), "max_steps": max_steps, "multi_language": multi_lang,
               "phrasings": phrasings, "seed_set": seed_set if first_seed is None else f"from {first_seed}",
               "wall_seconds": round(time.perf_counter() - start, 1)}
    markdown = ev.to_markdown(summary)
    _write_atomic(out / "results.md", markdown + "\n")
    _write_atomic(out / "results.csv", ev.to_csv(summary))
    _write_atomic(out / "results.json", json.dumps(summary, indent=2))
    ev.bar_chart(summary, out / "success.png")
    if store is not None:
        logged = ev.log_to_store(store, results, spec, identity, max_steps)
        store.close()
        print(f"logged {logged} episodes to {db}")
    if json_path is not None:
        _write_atomic(json_path, json.dumps(summary, indent=2))
    print(markdown)
    print(f"written to {out} in {summary['wall_seconds']:.0f} s")


@app.command()
def reproduce(
    config: str = typer.Option("cpu", help="Configuration every row is trained with (fields may be changed: "
                                             "cpu:final_conv_kernel=1)."),
    demos: int = typer.Option(10, min=1, help="Demos per task (collected under OUT/demos unless --data is given)."),
    data: Path = typer.Option(None, help="Reuse the demos under this dataset root (missing ones are collected)."),
    budget: int = typer.Option(None, "--budget", "--steps", min=1,
                               help="Training steps per row, the same for every row (default: the config's)."),
    tasks: str = typer.Option("all", help="'all' or comma-separated task names."),
    rows: str = typer.Option("all", help="'all' or comma-separated rows: image_bc, obs_only, obs_skill, obs_lang, "
                                         "single_lang, multi_lang."),
    episodes: int = typer.Option(25, min=1, help="Evaluation episodes per task and row (held-out seeds)."),
    max_steps: int = typer.Option(25, min=1, help="Keyframe actions per episode."),
    workers: int = typer.Option(2, min=1, help="Parallel simulator processes for demos and evaluation."),
    out: Path = typer.Option(Path("runs/reproduce"), help="One run folder per row, table1.md, table1.json and "
                                                          "table1.png (bars beside the paper)."),
) -> None:
    """The paper's Table 1 on our suite: train every row with the same budget, evaluate all,
    print our table beside the paper's. Resumable: finished rows are reused."""
    from backend.reproduce import reproduce as run_reproduce
    from backend.reproduce import to_markdown
    from model.config import ABLATIONS, get_config

    try:
        get_config(config)
    except ValueError as exc:
        _fail(str(exc))
    chosen_rows = ABLATIONS if rows == "all" else tuple(r.strip() for r in rows.split(",") if r.strip())
    unknown = [r for r in chosen_rows if r not in ABLATIONS]
    if unknown or not chosen_rows:
        _fail(f"unknown rows {unknown}; choose from {', '.join(ABLATIONS)}")
    if data is not None and data.exists() and not data.is_dir():
        _fail(f"--data {data} is not a directory of demos")
    start = time.perf_counter()
    try:
        report = run_reproduce(config, out, _tasks_or_fail(tasks), demos=demos, data=data, steps=budget,
                               episodes=episodes, max_steps=max_steps, workers=workers, rows=chosen_rows)
    except (RuntimeError, ValueError, FileNotFoundError) as exc:
        _fail(str(exc))
    print(to_markdown(report))
    print(f"written to {out / 'table1.md'} in {time.perf_counter() - start:.0f} s")


@app.command()
def recipe(
    name: str = typer.Argument("default", help="Which recipe (backend/recipe.py): default, tiny."),
    out: Path = typer.Option(None, help="Working folder (default runs/recipe-NAME); a killed run resumes from it."),
    ship: Path = typer.Option(None, help="Also copy the finished agent (checkpoint.pt, card.json, its report "
                                         "episodes) into this folder, e.g. checkpoints/default."),
    workers: int = typer.Option(2, min=1, help="Parallel simulator processes for collection and evaluation."),
    as_json: bool = typer.Option(False, "--json", help=JSON_HELP),
) -> None:
    """Make an agent from nothing: collect the demos, train every stage, choose the decoding on the
    selection seeds, export, evaluate once on the report seeds (templates and paraphrases), and
    write its model card. Every stage resumes."""
    import shutil

    from backend.recipe import RECIPES, run as run_recipe

    if name not in RECIPES:
        _fail(f"unknown recipe {name!r}; choose from {', '.join(RECIPES)}")
    out = out or Path(f"runs/recipe-{name}")
    try:
        card = run_recipe(name, out, workers=workers, progress=not as_json,
                          log=(lambda message: None) if as_json else print)
    except (RuntimeError, ValueError, FileNotFoundError) as exc:
        _fail(str(exc))
    if ship is not None:
        ship.mkdir(parents=True, exist_ok=True)
        for file in ("checkpoint.pt", "card.json", "eval_episodes.jsonl"):
            tmp = ship / f".{file}.tmp"
            shutil.copyfile(out / "agent" / file, tmp)
            tmp.replace(ship / file)
    if as_json:
        print(json.dumps(card, indent=2))


@app.command()
def export(
    checkpoint: Path = typer.Option(..., help="A training checkpoint from `experact train`."),
    out: Path = typer.Option(..., help="Where to write the inference-only checkpoint."),
    results: Path = typer.Option(None, help="The `experact eval` results.json of this checkpoint: also write "
                                            "card.json beside OUT (provenance, hash, evaluation, end of the "
                                            "training log from metrics.jsonl beside CHECKPOINT)."),
    readout: str = typer.Option(None, help="How the exported agent reads the action's position from its heatmap "
                                           "unless told otherwise (Agent.load, `make serve`, `experact eval`): "
                                           "argmax, local_mean, shift_mean or shift_press; default: the source checkpoint's (argmax when "
                                           "it names none). With --results, the evaluation must have used it."),
    grasp_axis: float = typer.Option(None, min=0.0, help="The exported agent's approach-axis prior on grasps "
                                                         "unless told otherwise (metres; 0 off; see `experact eval "
                                                         "--grasp-axis`); default: the source checkpoint's. With "
                                                         "--results, the evaluation must have used it."),
) -> None:
    """Write an inference-only copy of a checkpoint (weights, config, text-encoder identity,
    provenance, default readout and grasp prior; no optimizer state): what ships under checkpoints/."""
    if out.resolve() == checkpoint.resolve():
        _fail("--out must differ from --checkpoint")
    if readout is not None:
        _readout_or_fail(readout)
    if grasp_axis is not None:
        _grasp_axis_or_fail(grasp_axis)
    _checkpoint_or_fail(checkpoint)
    from backend.evaluation import for_file, model_card
    from model.checkpoint import CheckpointError, export_for_inference

    card = None
    if results is not None:
        try:
            evaluation = json.loads(results.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            _fail(f"cannot read --results {results}: {exc}")
        if not isinstance(evaluation, dict):
            _fail(f"--results {results} is not an `experact eval` results.json (a JSON object)")
        try:  # made from the source first, so a wrong results file leaves nothing half-written
            card = model_card(checkpoint, evaluation, checkpoint.parent / "metrics.jsonl", readout=readout,
                              grasp_axis=grasp_axis)
        except (KeyError, TypeError, AttributeError, ValueError, CheckpointError) as exc:
            _fail(f"--results {results} does not describe this checkpoint: {exc}")
    try:
        chosen = {**({"readout": readout} if readout else {}),
                  **({"grasp_axis": grasp_axis} if grasp_axis is not None else {})}
        written = export_for_inference(checkpoint, out, decoding=chosen or None)
    except CheckpointError as exc:
        _fail(str(exc))
    print(f"{written}: {written.stat().st_size / 1e6:.1f} MB (from {checkpoint}, {checkpoint.stat().st_size / 1e6:.1f} MB)")
    if card is not None:
        card = for_file(card, written)
        _write_atomic(written.parent / "card.json", json.dumps(card, indent=2) + "\n")
        print(f"{written.parent / 'card.json'}: model card (evaluation mean {card['evaluation']['mean']:.1%})")


@app.command()
def analyze(
    checkpoint: Path = typer.Option(..., help="A checkpoint with a skill level."),
    data: Path = typer.Option(..., help="Demos to read the codes on (the simulator's task, variation, phase labels)."),
    compare: Path = typer.Option(None, help="A second checkpoint (another training seed): code-to-word stability."),
    out: Path = typer.Option(Path("runs/analysis"), help="Folder for analysis.json, analysis.md and the heatmaps."),
    as_json: bool = typer.Option(False, "--json", help=JSON_HELP),
) -> None:
    """Skill codes measured: usage and perplexity; NMI and purity of code vs task, variation and
    expert phase beside a shuffled-code chance baseline; code x phase and code x task heatmaps."""
    from backend.analysis import analyze as run_analyze
    from backend.analysis import to_markdown
    from model.checkpoint import CheckpointError
    from model.text import TextEncoderMismatchError

    if not data.is_dir():
        _fail(f"--data {data} is not a directory of demos")
    try:
        report = run_analyze(checkpoint, data, out, compare=compare)
    except (CheckpointError, TextEncoderMismatchError, ValueError, FileNotFoundError) as exc:
        _fail(str(exc))
    _write_atomic(out / "analysis.json", json.dumps(report, indent=2))
    _write_atomic(out / "analysis.md", to_markdown(report) + "\n")
    print(json.dumps(report, indent=2) if as_json else to_markdown(report))


@app.command()
def fit(
    checkpoint: Path = typer.Option(..., help="A checkpoint from `experact train` (or an exported one)."),
    data: Path = typer.Option(..., help="Demos to measure on: the training demos (does it fit them?) or held-out "
                                        "ones, e.g. `collect --first 10` (does it generalise?)."),
    tasks: str = typer.Option("all", help="'all' or comma-separated task names."),
    readout: str = typer.Option(None, help="How the position error reads the heatmap: argmax, local_mean, shift_mean or shift_press "
                                           "(as `experact eval --readout`); default: the checkpoint's own."),
    as_json: bool = typer.Option(False, "--json", help=JSON_HELP),
) -> None:
    """Does the agent fit its training demos? Loss per head and translation error (median,
    within 2 and 5 cm) on every keyframe transition, per task and per expert phase of the target (approach, grasp...),
    beside a scene-blind guess and how often it stays put where it should move: no augmentation, first phrasing."""
    _checkpoint_or_fail(checkpoint)  # the cheap checks first: the imports below take seconds
    if not data.is_dir():
        _fail(f"--data {data} is not a directory of demos")
    if readout is not None:
        _readout_or_fail(readout)
    from backend.fit import fit as run_fit
    from backend.fit import to_markdown
    from model.checkpoint import CheckpointError
    from model.text import TextEncoderMismatchError
    try:
        report = run_fit(checkpoint, data, tasks=None if tasks == "all" else _tasks_or_fail(tasks), readout=readout)
    except (CheckpointError, TextEncoderMismatchError, ValueError, FileNotFoundError) as exc:
        _fail(str(exc))
    print(json.dumps(report, indent=2) if as_json else to_markdown(report))


@app.command()
def replay(
    episodes: Path = typer.Argument(..., help="An episode log: `experact eval`'s episodes.jsonl (or its folder)."),
    tasks: str = typer.Option("all", help="'all' or comma-separated task names: replay only these."),
    seed: list[int] = typer.Option(None, help="Replay only the episode(s) with this seed (repeatable)."),
    steps: bool = typer.Option(True, "--steps/--summary", help="Print every step of every episode, or the "
                                                               "per-task summary alone."),
    as_json: bool = typer.Option(False, "--json", help=JSON_HELP),
) -> None:
    """What logged episodes did in the scene: each is stepped again in the simulator from its seed
    (deterministic; no cameras), and per step it says which body the action went nearest and which
    body (and link) the gripper holds after it; per task, the first body held. Says where a replay
    does not reproduce the logged outcome."""
    from tqdm import tqdm

    from backend import replay as replaying

    try:
        rows = replaying.load_episodes(episodes)
    except (FileNotFoundError, ValueError) as exc:
        _fail(str(exc))
    if tasks != "all":
        chosen = set(_tasks_or_fail(tasks))
        rows = [row for row in rows if row["task"] in chosen]
    if seed:
        seeds = set(seed)
        rows = [row for row in rows if int(row["seed"]) in seeds]
    if not rows:
        _fail(f"{episodes}: no episode of the tasks and seeds asked for")
    replayed = replaying.replay(rows, progress=lambda items, desc: tqdm(items, desc=desc, unit="episode",
                                                                         file=sys.stderr))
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
        None, min=0, help="Probe the layouts from this seed on instead: 0 gives the training demos' "
        "layouts (demo i has seed i). Default: the held-out evaluation seeds."),
    expert_steps: int = typer.Option(
        0, min=0, help="Probe a later decision: execute the scripted expert's first K waypoints (the agent "
        "acting on each observation before them) and probe the observation after them. 1 asks about the "
        "grasp, where the named object must be picked out; 0 (default) the first observation, mostly an approach."),
    as_json: bool = typer.Option(False, "--json", help=JSON_HELP),
) -> None:
    """Do the instruction's words reach the agent? On each task's first observation of held-out
    layouts (or after the expert's first K waypoints), every word is dropped and every word of a
    kind (colour, number, drawer position, side, meat) swapped for another, and the instruction of
    another target in the same scene named (the other jar of the two): how often the skill code
    changes, how far the action moves, and whether it moves toward the expert's new target."""
    names = _tasks_or_fail(tasks)  # the cheap checks first: the imports below take seconds
    _checkpoint_or_fail(checkpoint)
    from backend.grounding import EVAL_SEED_BASE, grounding, to_markdown
    from model.checkpoint import CheckpointError
    from model.text import TextEncoderMismatchError

    try:
        report = grounding(checkpoint, names, layouts, EVAL_SEED_BASE if first_seed is None else first_seed,
                           progress=not as_json, expert_steps=expert_steps)
    except (CheckpointError, TextEncoderMismatchError, ValueError, FileNotFoundError) as exc:
        _fail(str(exc))
    print(json.dumps(report, indent=2) if as_json else to_markdown(report))


@app.command()
def curves(
    runs: list[Path] = typer.Argument(..., help="Run folders written by `experact train` (their metrics.jsonl)."),
    out: Path = typer.Option(Path("runs/curves.png"), help="Where to write the plot (PNG)."),
    window: int = typer.Option(20, min=1, help="Rolling mean over this many log rows."),
    as_json: bool = typer.Option(False, "--json", help=JSON_HELP),
) -> None:
    """Training runs side by side: translation loss against steps and against wall-clock hours
    (a plot), and per run its steps, seconds per step and final losses."""
    from backend import curves as training_curves

    try:
        logs = {run: training_curves.load_metrics(run) for run in runs}  # each log read once
        summaries = [training_curves.summarize(run, rows) for run, rows in logs.items()]
        written = training_curves.plot({run.name: rows for run, rows in logs.items()}, out, window=window)
    except (FileNotFoundError, ValueError) as exc:
        _fail(str(exc))
    except KeyError as exc:
        _fail(f"a metrics row lacks {exc}: not a log written by `experact train`")
    if as_json:
        print(json.dumps({"runs": summaries, "plot": str(written)}, indent=2))
        return
    for row in summaries:
        print(f"{row['run']}: {row['steps']} steps in {row['seconds']:.0f} s ({row['seconds_per_step']:.2f} s/step); "
              f"loss {row['final_loss']:.2f}, translation {row['final_translation_loss']:.2f} "
              f"(mean of steps {row['tail_steps'][0]}-{row['tail_steps'][1]})")
    print(f"plot: {written}")


@app.command()
def compare(
    evaluations: list[Path] = typer.Argument(..., help="Folders written by `experact eval` (or their results.json)."),
    label: list[str] = typer.Option(None, help="A name per evaluation, in order (default: the folder's name)."),
    paper: str = typer.Option(None, help="Add a row of the paper's Table 1: obs_only, obs_skill, obs_lang, "
                                         "single_lang or multi_lang."),
    out: Path = typer.Option(Path("runs/compare.png"), help="Where to write the grouped bar chart (PNG)."),
    as_json: bool = typer.Option(False, "--json", help=JSON_HELP),
) -> None:
    """Evaluations side by side: success per task with 95% intervals (a table and a grouped bar
    chart), optionally beside a row of the paper's Table 1; says whether they share seeds, and
    where they do and their episode logs are there, compares each with the first episode by
    episode (wins, losses, sign test)."""
    from backend import compare as comparing

    labels = list(label or [])
    if labels and len(labels) != len(evaluations):
        _fail(f"give one --label per evaluation: {len(labels)} labels for {len(evaluations)} evaluations")
    labels = labels or [(path.parent if path.suffix == ".json" else path).name for path in evaluations]
    if len(set(labels)) != len(labels):
        _fail(f"the evaluations need distinct names, got {labels}: give --label for each")
    try:
        comparison = comparing.compare({name: comparing.load_results(path) for name, path in zip(labels, evaluations)},
                                       paper_row=paper,
                                       episodes={name: comparing.load_episodes(path)
                                                 for name, path in zip(labels, evaluations)})
    except (FileNotFoundError, ValueError) as exc:
        _fail(str(exc))
    written = comparing.plot(comparison, out)
    if as_json:
        print(json.dumps({**comparison, "plot": str(written)}, indent=2))
        return
    print(comparing.to_markdown(comparison))
    print(f"plot: {written}")


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


@bench_app.command("sim")
def bench_sim(
    tasks: str = typer.Option("all", help="'all' or comma-separated task names."),
    seeds: int = typer.Option(20, min=1, help="Held-out seeds per task for the expert success rate."),
    demos: int = typer.Option(10, min=0, help="Demos per task for the collection timing (0 skips it)."),
    workers: int = typer.Option(2, min=1, help="Worker processes."),
    as_json: bool = typer.Option(False, "--json", help=JSON_HELP),
) -> None:
    """Expert success per task with its keyframes (mean, most) and motion planning (time p50/p95,
    share of motions planned), time to render the 4 cameras, wall time to collect demos."""
    from sim import bench

    report = bench.run(_tasks_or_fail(tasks), seeds=seeds, demos=demos, workers=workers, progress=not as_json)
    if as_json:
        print(json.dumps(report, indent=2))
        return
    print(f"{'task':32s} {'expert':>7s} {'keyframes':>9s} {'most':>5s} {'planned':>8s} {'plan p50':>9s} {'p95':>7s}"
          f"  ({seeds} seeds)")
    for name, row in report["tasks"].items():
        p50 = f"{row['plan_ms_p50']:.0f} ms" if row["plan_ms_p50"] is not None else "-"
        p95 = f"{row['plan_ms_p95']:.0f} ms" if row["plan_ms_p95"] is not None else "-"
        print(f"{name:32s} {row['expert_success']:7.0%} {row['mean_keyframes']:9.1f} {row['max_keyframes']:5d} "
              f"{row['planned_share']:8.0%} {p50:>9s} {p95:>7s}")
        for failure in row["failures"][:3]:
            print(f"{'':34s}seed {failure['seed']}: {failure['reason']}")
    print(f"render 4 cameras: {report['render_ms']:.0f} ms")
    if report["collect_s"] is not None:
        print(f"collect {len(report['tasks'])} tasks x {demos} demos with {workers} workers: {report['collect_s']:.0f} s")


@bench_app.command("model")
def bench_model(
    configs: str = typer.Option("cpu,paper", help="Comma-separated configurations to measure, each "
                                          "NAME or NAME:FIELD=VALUE[:...] (e.g. cpu,cpu:final_conv_kernel=1)."),
    repeats: int = typer.Option(10, min=1, help="Timed repeats for voxelize and act."),
    train_steps: int = typer.Option(3, min=1, help="Timed training steps."),
    as_json: bool = typer.Option(False, "--json", help=JSON_HELP),
) -> None:
    """Voxelize ms (4 x 128 x 128 points), train step seconds and peak memory, act ms p50/p95,
    parameter counts, for each configuration (each in its own process)."""
    from model import bench
    from model.config import get_config

    names = [n.strip() for n in configs.split(",") if n.strip()]
    try:
        for name in names:
            get_config(name)
    except ValueError as exc:
        _fail(str(exc))
    report = bench.run(names, repeats=repeats, train_steps=train_steps)
    if as_json:
        print(json.dumps(report, indent=2))
        return
    for name, row in report["configs"].items():
        print(f"{name}: {row['voxel_size']}^3 voxels, {row['parameters']['total']:,} parameters "
              f"(policy {row['parameters']['policy']:,}, skill {row['parameters']['skill']:,})")
        print(f"  voxelize {row['points']:,} points: {row['voxelize_ms']:.1f} ms")
        print(f"  train step (batch {row['train_batch_size']}): {row['train_step_s']:.2f} s, "
              f"peak memory {row['peak_memory_mb']:,.0f} MB")
        print(f"  act: p50 {row['act_ms_p50']:.0f} ms, p95 {row['act_ms_p95']:.0f} ms")
    if report["voxelize_paper_vs_target"] is not None:
        print(f"voxelize at 100^3 is {report['voxelize_paper_vs_target']:.2f} x the {report['voxelize_target_ms']:.0f} "
              "ms target")


@bench_app.command("text")
def bench_text(
    encoders: str = typer.Option("available", help="Comma-separated text encoders: minilm, clip, clip-random, or "
                                                   "'available' (every one this machine has weights for)."),
    as_json: bool = typer.Option(False, "--json", help=JSON_HELP),
) -> None:
    """Does each text encoder keep a word the same across phrasings? Per word kind (colour, drawer,
    number, side, object): same word in other phrasings against other words in the same phrasing
    (centred cosine), and how often a word's nearest neighbour in other phrasings is itself."""
    from model.config import TEXT_ENCODERS

    names = [n.strip() for n in encoders.split(",") if n.strip()]
    if names != ["available"] and (not names or any(n not in TEXT_ENCODERS for n in names)):
        _fail(f"--encoders takes 'available' or names from {', '.join(TEXT_ENCODERS)}, got {encoders!r}")
    import warnings

    from model import word_probe
    from model.text import ClipTextEncoder, MiniLMTextEncoder, TextEncoderWeightsError, clip_weights_available

    if names == ["available"]:
        names = ["minilm", *(["clip"] if clip_weights_available() else []), "clip-random"]
    built = {}
    for name in names:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # the random tower's warning: it is asked for here
                built[name] = (MiniLMTextEncoder() if name == "minilm" else
                               ClipTextEncoder(random_seed=0) if name == "clip-random" else ClipTextEncoder())
        except (TextEncoderWeightsError, FileNotFoundError) as exc:
            _fail(str(exc))
    report = word_probe.run(built)
    if as_json:
        print(json.dumps(report, indent=2))
        return
    for name, row in report.items():
        identity = row["identity"]
        typer.secho(f"{name}: {identity['name']} from {identity['source']}", bold=True)
        print(f"  {'kind':8s} {'words':>5s} {'same word':>10s} {'other word':>11s} {'nearest = same':>15s}")
        for kind, cells in row["kinds"].items():
            print(f"  {kind:8s} {cells['words']:5d} {cells['same_word_cos']:10.2f} {cells['other_word_cos']:11.2f} "
                  f"{cells['nearest_neighbour_accuracy']:15.0%}")


@bench_app.command("grounding")
def bench_grounding(
    levels: str = typer.Option("direct,relational", help="Comma-separated levels: direct, relational."),
    config: str = typer.Option("cpu", help="Configuration to train (NAME or NAME:FIELD=VALUE[:...])."),
    demos: int = typer.Option(40, min=1, help="Training layouts per level."),
    partners: int = typer.Option(0, min=0, help="Per layout, up to this many more demos of the same scene with "
                                                "another block (or target) named: the words the only difference."),
    steps: int = typer.Option(600, min=1, help="Training steps per level."),
    episodes: int = typer.Option(40, min=1, help="Held-out layouts scored per level."),
    out: Path = typer.Option(Path("runs/grounding"), help="Folder for the demos and runs (resumed if there)."),
    as_json: bool = typer.Option(False, "--json", help=JSON_HELP),
) -> None:
    """Can the policy pick its target by the words? Per level (direct: the named block;
    relational: behind the named block, away from the named target), demos are collected, the
    policy trained with the training loop, and the first action scored on held-out layouts: the
    share within one block (5 cm) of the expert's keyframe, and the seconds it all took."""
    from backend.grounding_levels import LEVELS
    from model.config import get_config

    chosen = [name.strip() for name in levels.split(",") if name.strip()]
    if not chosen or any(name not in LEVELS for name in chosen):
        _fail(f"--levels takes names from {', '.join(LEVELS)}, got {levels!r}")
    try:
        spec = get_config(f"{config}:steps={steps}")
    except ValueError as exc:
        _fail(str(exc))
    from backend import grounding_levels

    report = grounding_levels.run(chosen, out, spec.with_ablation("multi_lang"), demos, episodes, partners,
                                  progress=not as_json)
    if as_json:
        print(json.dumps(report, indent=2))
        return
    for level, row in report.items():
        print(f"{level}: {row['accuracy']:.0%} of {row['episodes']} held-out layouts within {row['hit_radius_m'] * 100:.0f} cm "
              f"(median error {row['median_error_m'] * 100:.1f} cm; nearest the named one: {row['chose_named']:.0%}), "
              f"{row['demos']} demos ({row['layouts']} layouts), "
              f"{row['steps']} steps of "
              f"{row['config']} on {row['text_encoder']}, {row['seconds']:.0f} s")


@bench_app.command("api")
def bench_api(
    checkpoint: Path = typer.Option(None, help="Agent checkpoint (default: the shipped one, else untrained cpu)."),
    untrained: str = typer.Option(None, help="Measure a randomly initialised agent of this config instead."),
    predicts: int = typer.Option(50, min=1, help="/predict calls per measurement."),
    concurrency: int = typer.Option(10, min=1, help="Calls in flight for the concurrent measurement."),
    episodes: int = typer.Option(10, min=1, help="Live episodes to queue."),
    max_steps: int = typer.Option(5, min=1, max=50, help="Step limit of each live episode."),
    workers: int = typer.Option(2, min=1, help="Simulator worker threads."),
    as_json: bool = typer.Option(False, "--json", help=JSON_HELP),
) -> None:
    """/predict latency p50/p95 (sequential and concurrent) and live episodes per minute,
    over real HTTP, against a throw-away database."""
    import tempfile

    from backend import bench
    from backend.service import Settings

    if checkpoint is not None and not checkpoint.is_file():
        _fail(f"checkpoint {checkpoint} does not exist")
    with tempfile.TemporaryDirectory() as folder:
        settings = Settings(db_url=f"sqlite:///{folder}/bench.db", checkpoint=str(checkpoint) if checkpoint else None,
                            untrained_config=untrained, viewer=False, workers=workers, port=0)
        report = bench.run(settings, predicts=predicts, concurrency=concurrency, episodes=episodes,
                           max_steps=max_steps)
    if as_json:
        print(json.dumps(report, indent=2))
        return
    p, c, e = report["predict_ms"], report["predict_concurrent_ms"], report["episodes"]
    print(f"{report['model']} ({'trained' if report['trained'] else 'untrained'}, {report['image_size']} px)")
    print(f"  /predict sequential: p50 {p['p50']:.0f} ms, p95 {p['p95']:.0f} ms ({p['n']} calls)")
    print(f"  /predict {c['concurrency']} in flight: p50 {c['p50']:.0f} ms, p95 {c['p95']:.0f} ms, "
          f"{c['per_second']:.1f} calls/s")
    print(f"  live episodes: {e['count']} x <= {e['max_steps']} steps ({e['steps']} steps) in {e['seconds']:.1f} s "
          f"with {e['workers']} workers = {e['per_minute']:.1f} episodes/min")


@app.command()
def serve(
    host: str = typer.Option("127.0.0.1", help="Address to bind. Anything but loopback needs $EXPERACT_API_TOKEN."),
    port: int = typer.Option(8000, min=0, max=65535, help="Port of the dashboard and API."),
    db: str = typer.Option(None, help="SQLAlchemy URL of the skill log (default: sqlite file data/experact.db)."),
    checkpoint: Path = typer.Option(None, help="Agent checkpoint (default: the shipped one, else an untrained agent)."),
    untrained: str = typer.Option(None, help="Serve a randomly initialised agent of this config (cpu, tiny) instead."),
    workers: int = typer.Option(2, min=1, max=16, help="Simulator worker threads for live episodes."),
    max_queue: int = typer.Option(64, min=1, help="Live episodes that may wait; more are refused with 503."),
    viewer_port: int = typer.Option(8080, min=0, max=65535, help="Port of the Viser 3D viewer."),
    no_viewer: bool = typer.Option(False, "--no-viewer", help="Do not start the 3D viewer."),
) -> None:
    """The dashboard and API: skill word clouds, live episodes, /predict and the 3D viewer.

    Prints the URLs, then serves until Ctrl-C. API docs at /docs (see docs/api.md).
    """
    import uvicorn

    from backend.app import create_app
    from backend.service import DEFAULT_DB_URL, Settings

    if checkpoint is not None and untrained is not None:
        _fail("give --checkpoint or --untrained, not both")
    if untrained is not None:
        from model.config import CONFIGS

        if untrained not in CONFIGS:
            _fail(f"unknown config {untrained!r}; known: {', '.join(CONFIGS)}")
    if checkpoint is not None and not checkpoint.is_file():
        _fail(f"checkpoint {checkpoint} does not exist")
    db_url = db or DEFAULT_DB_URL
    if db is None:
        Path(DEFAULT_DB_URL.removeprefix("sqlite:///")).parent.mkdir(parents=True, exist_ok=True)
    settings = Settings.from_env(host=host, port=port, db_url=db_url, workers=workers, max_queue=max_queue,
                                 checkpoint=str(checkpoint) if checkpoint else None, untrained_config=untrained,
                                 viewer=not no_viewer, viewer_port=viewer_port)
    def announce(services) -> None:
        shown = "localhost" if host == "127.0.0.1" else host
        model = services.agent
        state = "TRAINED" if model.trained_steps else "UNTRAINED (random weights)"
        typer.secho(f"Ex-PerAct workbench: {model.config.name}, {state}, from {model.source}", bold=True)
        print(f"  dashboard  http://{shown}:{port}/")
        print(f"  API docs   http://{shown}:{port}/docs")
        viewer = services.viewer_url
        print(f"  viewer     {viewer + ' (this machine only)' if viewer and host != '127.0.0.1' else viewer or 'off'}")
        print(f"  database   {db_url}", flush=True)

    from backend.service import load_agent
    from db import DatabaseError, Store
    from model.checkpoint import CheckpointError

    try:
        Store(db_url).close()  # a bad URL or file fails here with a sentence, not in a server traceback
    except DatabaseError as exc:
        _fail(str(exc))
    try:
        settings.validate()
        agent = load_agent(settings)  # a damaged checkpoint fails here, before the port or the log is touched
    except (CheckpointError, ValueError, OSError, RuntimeError) as exc:
        _fail(str(exc))
    try:  # bound before the server registers in the log: a second server on a busy port changes nothing there
        sock = socket.create_server((host, port))
    except OSError as exc:
        _fail(f"cannot listen on {host}:{port}: {os.strerror(exc.errno) if exc.errno else exc}")
    port = sock.getsockname()[1]  # --port 0: the one the system chose, for the banner
    web = create_app(settings, on_ready=announce, agent=agent)
    uvicorn.Server(uvicorn.Config(web, log_level="warning")).run(sockets=[sock])


def main() -> None:  # pragma: no cover - the console entry point
    try:
        app()
    except BrokenPipeError:
        sys.exit(0)
