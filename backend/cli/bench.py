"""`experact bench ...`: the benchmarks (figures, not pass/fail)."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from backend.cli import bench_app
from backend.cli.common import JSON_HELP, fail, tasks_or_fail


@bench_app.command("sim")
def bench_sim(
    tasks: str = typer.Option("all", help="'all' or comma-separated task names."),
    seeds: int = typer.Option(20, min=1, help="Held-out seeds per task for the expert success rate."),
    demos: int = typer.Option(10, min=0, help="Demos per task for the collection timing (0 skips it)."),
    workers: int = typer.Option(2, min=1, help="Worker processes."),
    as_json: bool = typer.Option(False, "--json", help=JSON_HELP),
) -> None:
    """Expert success per task with its keyframes (mean beside RLBench's, most, actions until the
    success check holds) and motion planning (time p50/p95, share of motions planned), time to render the 4 cameras, wall time to collect demos."""
    from sim import bench

    report = bench.run(tasks_or_fail(tasks), seeds=seeds, demos=demos, workers=workers, progress=not as_json)
    if as_json:
        print(json.dumps(report, indent=2))
        return
    print(
        f"{'task':32s} {'expert':>7s} {'keyframes':>9s} {'RLBench':>8s} {'most':>5s} {'to success':>10s} "
        f"{'planned':>8s} {'plan p50':>9s} {'p95':>7s}  ({seeds} seeds)"
    )
    for name, row in report["tasks"].items():
        p50 = f"{row['plan_ms_p50']:.0f} ms" if row["plan_ms_p50"] is not None else "-"
        p95 = f"{row['plan_ms_p95']:.0f} ms" if row["plan_ms_p95"] is not None else "-"
        rlbench = f"{row['rlbench_keyframes']:.1f}" if row["rlbench_keyframes"] is not None else "-"
        print(
            f"{name:32s} {row['expert_success']:7.0%} {row['mean_keyframes']:9.2f} {rlbench:>8s} "
            f"{row['max_keyframes']:5d} {row['mean_until_success']:10.2f} {row['planned_share']:8.0%} {p50:>9s} {p95:>7s}"
        )
        for failure in row["failures"][:3]:
            print(f"{'':34s}seed {failure['seed']}: {failure['reason']}")
    print(f"render 4 cameras: {report['render_ms']:.0f} ms")
    if report["collect_s"] is not None:
        print(
            f"collect {len(report['tasks'])} tasks x {demos} demos with {workers} workers: {report['collect_s']:.0f} s"
        )


@bench_app.command("model")
def bench_model(
    configs: str = typer.Option(
        "cpu,paper",
        help="Comma-separated configurations to measure, each "
        "NAME or NAME:FIELD=VALUE[:...] (e.g. cpu,c2f,views,cpu:final_conv_kernel=1).",
    ),
    repeats: int = typer.Option(10, min=1, help="Timed repeats for voxelize and act."),
    train_steps: int = typer.Option(3, min=1, help="Timed training steps."),
    as_json: bool = typer.Option(False, "--json", help=JSON_HELP),
) -> None:
    """Voxelize ms (4 x 128 x 128 points), train step seconds (and per sample) and peak memory, act
    ms p50/p95, action resolution, parameter counts, for each configuration (each in its own process)."""
    from model import bench
    from model.configs import get_config

    names = [n.strip() for n in configs.split(",") if n.strip()]
    try:
        for name in names:
            get_config(name)
    except ValueError as exc:
        fail(str(exc))
    report = bench.run(names, repeats=repeats, train_steps=train_steps)
    if as_json:
        print(json.dumps(report, indent=2))
        return
    for name, row in report["configs"].items():
        print(
            f"{name}: {row['bottom_level']} bottom level, action resolution {100 * row['action_resolution_m']:.2f} cm, "
            f"{row['parameters']['total']:,} parameters (policy {row['parameters']['policy']:,}, "
            f"skill {row['parameters']['skill']:,})"
        )
        print(
            f"  voxelize {row['points']:,} points into {row['voxels_per_side']}^3: {row['voxelize_ms']:.1f} ms"
        )
        print(
            f"  train step (batch {row['train_batch_size']}): {row['train_step_s']:.2f} s "
            f"({row['train_seconds_per_sample']:.3f} s a sample), peak memory {row['peak_memory_mb']:,.0f} MB"
        )
        print(f"  act: p50 {row['act_ms_p50']:.0f} ms, p95 {row['act_ms_p95']:.0f} ms")
    if report["voxelize_paper_vs_target"] is not None:
        print(
            f"voxelize at 100^3 is {report['voxelize_paper_vs_target']:.2f} x the {report['voxelize_target_ms']:.0f} "
            "ms target"
        )


@bench_app.command("text")
def bench_text(
    encoders: str = typer.Option(
        "available",
        help="Comma-separated text encoders: minilm, clip, clip-random, or "
        "'available' (every one this machine has weights for).",
    ),
    as_json: bool = typer.Option(False, "--json", help=JSON_HELP),
) -> None:
    """Does each text encoder keep a word the same across phrasings? Per word kind (colour, drawer,
    number, side, object): same word in other phrasings against other words in the same phrasing
    (centred cosine), and how often a word's nearest neighbour in other phrasings is itself."""
    from model.config import TEXT_ENCODERS

    names = [n.strip() for n in encoders.split(",") if n.strip()]
    if names != ["available"] and (not names or any(n not in TEXT_ENCODERS for n in names)):
        fail(f"--encoders takes 'available' or names from {', '.join(TEXT_ENCODERS)}, got {encoders!r}")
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
                built[name] = (
                    MiniLMTextEncoder()
                    if name == "minilm"
                    else ClipTextEncoder(random_seed=0)
                    if name == "clip-random"
                    else ClipTextEncoder()
                )
        except (TextEncoderWeightsError, FileNotFoundError) as exc:
            fail(str(exc))
    report = word_probe.run(built)
    if as_json:
        print(json.dumps(report, indent=2))
        return
    for name, row in report.items():
        identity = row["identity"]
        typer.secho(f"{name}: {identity['name']} from {identity['source']}", bold=True)
        print(f"  {'kind':8s} {'words':>5s} {'same word':>10s} {'other word':>11s} {'nearest = same':>15s}")
        for kind, cells in row["kinds"].items():
            print(
                f"  {kind:8s} {cells['words']:5d} {cells['same_word_cos']:10.2f} {cells['other_word_cos']:11.2f} "
                f"{cells['nearest_neighbour_accuracy']:15.0%}"
            )


@bench_app.command("grounding")
def bench_grounding(
    levels: str = typer.Option("direct,relational", help="Comma-separated levels: direct, relational."),
    config: str = typer.Option(
        None,
        help="Configuration to train at every level (NAME or NAME:FIELD=VALUE[:...]); default: each "
        "level's measured recipe on the shipped design (docs/lab/grounding.md).",
    ),
    demos: int = typer.Option(None, min=1, help="Training layouts per level; default: the level's recipe's."),
    partners: int = typer.Option(
        0,
        min=0,
        help="Per layout, up to this many more demos of the same scene with "
        "another block (or target) named: the words the only difference.",
    ),
    steps: int = typer.Option(None, min=1, help="Training steps per level; default: the level's recipe's."),
    episodes: int = typer.Option(40, min=1, help="Held-out layouts scored per level."),
    training_layouts: int = typer.Option(
        0,
        min=0,
        help="Also score this many of the training layouts (what the policy fitted; outside the seconds).",
    ),
    out: Path = typer.Option(
        Path("runs/grounding"), help="Folder for the demos and runs (resumed if there)."
    ),
    as_json: bool = typer.Option(False, "--json", help=JSON_HELP),
) -> None:
    """Can the policy pick its target by the words? Per level (direct: the named block;
    relational: behind the named block, away from the named target), demos are collected, the
    policy trained with the training loop, and the first action scored on held-out layouts: the
    share within one block (5 cm) of the expert's keyframe, and the seconds it all took. By
    default each level trains its recipe (direct: 120 layouts, 1,000 steps; relational: 120,
    3,000) on the shipped design."""
    from backend.lab import grounding_levels

    chosen = [name.strip() for name in levels.split(",") if name.strip()]
    if not chosen or any(name not in grounding_levels.LEVELS for name in chosen):
        fail(f"--levels takes names from {', '.join(grounding_levels.LEVELS)}, got {levels!r}")
    try:
        setups = {level: grounding_levels.level_setup(level, config, demos, steps) for level in chosen}
    except ValueError as exc:
        fail(str(exc))
    report = grounding_levels.run(
        setups, out, episodes, partners, progress=not as_json, training_layouts=training_layouts
    )
    if as_json:
        print(json.dumps(report, indent=2))
        return
    for level, row in report.items():
        print(
            f"{level}: {row['accuracy']:.0%} of {row['episodes']} held-out layouts within {row['hit_radius_m'] * 100:.0f} cm "
            f"(median error {row['median_error_m'] * 100:.1f} cm; {_choices(row)}), "
            f"{row['demos']} demos ({row['layouts']} layouts), "
            f"{row['steps']} steps of "
            f"{row['config']} on {row['text_encoder']}, {row['seconds']:.0f} s"
        )
        if "training" in row:
            fitted = row["training"]
            print(
                f"  on {fitted['episodes']} of its training layouts: {fitted['accuracy']:.0%} ({_choices(fitted)})"
            )


def _choices(scores: dict) -> str:
    """Which candidate the first actions lay nearest, as `bench grounding` prints it."""
    named = f"nearest the named one: {scores['chose_named']:.0%}"
    if "chose_named_block" in scores:
        named += f", on the named block: {scores['chose_named_block']:.0%}"
    return named


@bench_app.command("api")
def bench_api(
    checkpoint: Path = typer.Option(
        None, help="Agent checkpoint (default: the shipped one, else untrained cpu)."
    ),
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

    from backend.service import bench
    from backend.service.settings import Settings

    if checkpoint is not None and not checkpoint.is_file():
        fail(f"checkpoint {checkpoint} does not exist")
    with tempfile.TemporaryDirectory() as folder:
        settings = Settings(
            db_url=f"sqlite:///{folder}/bench.db",
            checkpoint=str(checkpoint) if checkpoint else None,
            untrained_config=untrained,
            viewer=False,
            workers=workers,
            port=0,
        )
        report = bench.run(
            settings, predicts=predicts, concurrency=concurrency, episodes=episodes, max_steps=max_steps
        )
    if as_json:
        print(json.dumps(report, indent=2))
        return
    p, c, e = report["predict_ms"], report["predict_concurrent_ms"], report["episodes"]
    print(f"{report['model']} ({'trained' if report['trained'] else 'untrained'}, {report['image_size']} px)")
    print(f"  /predict sequential: p50 {p['p50']:.0f} ms, p95 {p['p95']:.0f} ms ({p['n']} calls)")
    print(
        f"  /predict {c['concurrency']} in flight: p50 {c['p50']:.0f} ms, p95 {c['p95']:.0f} ms, "
        f"{c['per_second']:.1f} calls/s"
    )
    print(
        f"  live episodes: {e['count']} x <= {e['max_steps']} steps ({e['steps']} steps) in {e['seconds']:.1f} s "
        f"with {e['workers']} workers = {e['per_minute']:.1f} episodes/min"
    )
