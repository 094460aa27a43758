"""Collect scripted-expert demos for many tasks in parallel worker processes, resumably.

Demo `i` of a task uses seed `i` (training seeds live below `EVAL_SEED_BASE`; evaluation
draws its held-out seeds above it). `first` starts the numbering elsewhere, so that demos of
seeds a model was not trained on (a validation set for `experact fit`) are one command. When
the expert fails on a seed (a layout it cannot solve, as happens in RLBench too), the next
candidate `i + k * RETRY_STRIDE` is tried and the seed actually used is recorded in the episode.

With `partners` K, each layout is also recorded with up to K other variations that name
something in its scene (the middle and top drawers of the same cabinet; the other of the two
jars, or of the two bulb holders; `TaskEnv.same_layout_variations`):
demos that differ only in the instruction and the target. With ten layouts and one variation
each, the scene alone tells which demo is which, so a policy can fit every target without
reading a word (measured with `experact words`); a partner makes the word the only cue.
Partners are saved as `seed_NNNNNN_vK` beside their layout's demo.
"""

from __future__ import annotations

import os
import shutil
import threading
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

from filelock import FileLock, Timeout
from tqdm import tqdm

from sim import seeds
from sim.demo import ExpertFailedError, episode_dir, is_complete, read_meta, record_demo, save_demo
from sim.env import TaskEnv

EVAL_SEED_BASE = seeds.SELECTION  # held-out seeds start here (sim/seeds.py)
RETRY_STRIDE = 10_000
MAX_ATTEMPTS = 5
LOCKS = ".locks"  # under the dataset root: one lock file per task and demo index (hidden: not a task)


@dataclass
class CollectResult:
    task: str
    index: int
    seed: int | None
    path: str | None
    skipped: bool
    attempts: int
    seconds: float
    error: str | None = None
    partners: list[str] | None = None  # the layout partners' folders (new or already there)


def candidate_seeds(index: int) -> list[int]:
    return [index + k * RETRY_STRIDE for k in range(MAX_ATTEMPTS)]


def check_indices(first: int, demos: int) -> None:
    """Demo indices must stay below RETRY_STRIDE, or one demo's retry seed would be another's seed."""
    if first < 0 or demos < 1 or first + demos > RETRY_STRIDE:
        raise ValueError(f"demo indices {first}..{first + demos - 1} must lie within 0..{RETRY_STRIDE - 1}")


def existing_episode(root: Path, task: str, index: int) -> Path | None:
    for seed in candidate_seeds(index):
        path = episode_dir(root, task, seed)
        if is_complete(path):
            return path
    return None


def collect_one(
    task: str,
    index: int,
    root: str,
    image_size: int,
    frame_every: int,
    variation: int | None = None,
    partners: int = 0,
) -> CollectResult:
    """Demo `index` of `task` (and its partners), unless complete already. One process at a time
    records a given index (a lock file under OUT/.locks), so two runs never write one seed."""
    root_path = Path(root)
    locks = root_path / LOCKS / task
    locks.mkdir(parents=True, exist_ok=True)
    with FileLock(locks / f"index_{index:06d}.lock"):
        _clean_leftovers(root_path, task, index)
        return _collect_locked(task, index, root_path, image_size, frame_every, variation, partners)


def _clean_leftovers(root: Path, task: str, index: int) -> int:
    """Temporary folders of this index's seeds that a killed writer left (under the lock no one
    else is writing them); how many."""
    cleared = 0
    for seed in candidate_seeds(index):
        final = episode_dir(root, task, seed)
        for pattern in (f".{final.name}.*.tmp", f".{final.name}_v*.tmp"):  # its own and its partners'
            for leftover in final.parent.glob(pattern):
                shutil.rmtree(leftover, ignore_errors=True)
                cleared += 1
    return cleared


def _collect_locked(
    task: str,
    index: int,
    root_path: Path,
    image_size: int,
    frame_every: int,
    variation: int | None,
    partners: int,
) -> CollectResult:
    start = time.perf_counter()
    found = existing_episode(root_path, task, index)
    if found is not None and partners == 0:  # nothing to record: no simulator needed
        return CollectResult(task, index, None, str(found), True, 0, time.perf_counter() - start)
    with TaskEnv(task, image_size=image_size) as env:
        if found is not None:
            result = CollectResult(task, index, None, str(found), True, 0, 0.0)
        else:
            result = _record_layout(env, task, index, root_path, image_size, frame_every, variation)
        if result.path is not None and partners > 0:
            meta = read_meta(result.path)
            result.partners = _record_partners(env, meta, root_path, image_size, frame_every, partners)
    result.seconds = time.perf_counter() - start
    return result


def _record_layout(
    env: TaskEnv, task: str, index: int, root: Path, image_size: int, frame_every: int, variation: int | None
) -> CollectResult:
    errors = []
    for attempt, seed in enumerate(candidate_seeds(index), start=1):
        try:
            demo = record_demo(task, seed, variation, image_size=image_size, frame_every=frame_every, env=env)
        except ExpertFailedError as exc:
            errors.append(str(exc))
            continue
        return CollectResult(task, index, seed, str(save_demo(demo, root)), False, attempt, 0.0)
    return CollectResult(task, index, None, None, False, MAX_ATTEMPTS, 0.0, error="; ".join(errors))


def _record_partners(
    env: TaskEnv, meta: dict, root: Path, image_size: int, frame_every: int, limit: int
) -> list[str]:
    """Up to `limit` demos of other variations on the layout's seed and scene; a variation the
    expert fails on is passed over for the next one."""
    seed, own = meta["seed"], meta["variation"]
    env.reset(seed, own, render=False)
    paths = []
    for other in env.iter_same_layout_variations(seed):  # lazily: stop at `limit`, not after all 60
        path = episode_dir(root, meta["task"], seed, other)
        if not is_complete(path):
            try:
                # the iterator left the env reset as this partner: its layout_variation is the one to build
                demo = record_demo(
                    meta["task"],
                    seed,
                    other,
                    image_size=image_size,
                    frame_every=frame_every,
                    env=env,
                    layout_variation=env.layout_variation,
                )
            except ExpertFailedError:
                continue
            demo.meta["partner_of"] = own
            path = save_demo(demo, root)
        paths.append(str(path))
        if len(paths) >= limit:
            break
    return paths


def collect(
    tasks: list[str],
    demos: int,
    root: str,
    workers: int = 2,
    image_size: int = 128,
    frame_every: int = 10,
    progress: bool = True,
    variation: int | None = None,
    first: int = 0,
    partners: int = 0,
) -> list[CollectResult]:
    """Demos `first .. first + demos - 1` of each task. `variation` None: each seed picks its own
    (uniformly); else every demo uses that one. `partners`: up to that many same-scene variations
    of each layout too."""
    check_indices(first, demos)
    swept = sweep_stale(Path(root))
    if swept and progress:
        print(f"cleared {swept} unfinished demo folders a killed collect left under {root}")
    jobs = [(task, index) for task in tasks for index in range(first, first + demos)]
    results: list[CollectResult] = []
    bar = tqdm(total=len(jobs), desc="collect", unit="demo", disable=not progress)
    if workers <= 1:
        for task, index in jobs:
            results.append(collect_one(task, index, root, image_size, frame_every, variation, partners))
            bar.update()
    else:
        with ProcessPoolExecutor(max_workers=workers, initializer=_die_with, initargs=(os.getpid(),)) as pool:
            futures = [
                pool.submit(collect_one, task, index, root, image_size, frame_every, variation, partners)
                for task, index in jobs
            ]
            for future in as_completed(futures):
                results.append(future.result())
                bar.set_postfix_str(results[-1].task)
                bar.update()
    bar.close()
    return sorted(results, key=lambda r: (tasks.index(r.task), r.index))


def sweep_stale(root: Path) -> int:
    """Clear what a killed `collect` left under `root`: the unfinished `.tmp` folders of each demo
    index whose lock nobody holds (a kill releases a lock: flock dies with its process; a live
    collect holds its own), and those of an index without a lock file. The lock files stay: removing
    one that another collect is about to open would let two writers hold "the" lock. Returns how
    many folders went."""
    cleared = 0
    locks = root / LOCKS
    for lock_file in sorted(locks.glob("*/index_*.lock")) if locks.is_dir() else []:
        task, index = lock_file.parent.name, int(lock_file.stem.removeprefix("index_"))
        lock = FileLock(lock_file, timeout=0)
        try:
            lock.acquire()
        except Timeout:  # a running collect is recording this index
            continue
        try:
            cleared += _clean_leftovers(root, task, index)
        finally:
            lock.release()
    for leftover in sorted(root.glob("*/.seed_*.tmp")):  # no lock file left to say whose they were
        index = int(leftover.name.removeprefix(".seed_").split(".")[0].split("_")[0]) % RETRY_STRIDE
        if not (locks / leftover.parent.name / f"index_{index:06d}.lock").exists():
            shutil.rmtree(leftover, ignore_errors=True)
            cleared += 1
    return cleared


def _die_with(parent: int) -> None:
    """In each worker: exit when the collecting process is gone (killed with -9, it cannot stop
    its pool), rather than record on with no one to report to."""

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()
