"""Live episodes: a bounded queue and a pool of simulator worker threads.

Requests never run an episode themselves: `submit` writes the queued episode to the
database and returns; a worker (each with its own PyBullet clients and its own agent over
the shared network) plays it and writes every step as it happens, so the page's event
stream and `GET /episodes/{id}` read progress from the database alone.
"""

from __future__ import annotations

import logging
import queue
import threading
from dataclasses import dataclass

from backend.evaluation.rollout import play
from backend.service.codec import png_bytes
from backend.service.settings import sibling
from backend.service.step_scene import scene_from_outputs
from db import Lease, LeaseLostError, Store
from model.agent import Agent
from sim.env import TaskEnv

log = logging.getLogger(__name__)


class QueueFullError(RuntimeError):
    pass


class LeaseGoneError(RuntimeError):
    """This server lost its lease on the skill log (a peer swept it as gone): it takes no more work."""


@dataclass(frozen=True)
class EpisodeJob:
    id: int
    task: str
    variation: int
    seed: int
    instruction: str
    max_steps: int = 25
    force_code: int | None = None


def frames_of(observation) -> dict[str, bytes]:
    return {name: png_bytes(frame.rgb) for name, frame in observation.cameras.items()}


class EpisodeRunner:
    def __init__(
        self,
        store: Store,
        agent: Agent,
        workers: int = 2,
        max_queue: int = 64,
        lease: Lease | None = None,
        lease_lost: threading.Event | None = None,
    ):
        self.store = store
        self.agent = agent
        self.lease = (
            lease  # the episodes it queues are this server's, and written only while they are (db: servers)
        )
        self.lease_lost = (
            lease_lost or threading.Event()
        )  # set by the heartbeat when a peer swept this server
        self._queue: queue.Queue[EpisodeJob | None] = queue.Queue(maxsize=max_queue)
        self._threads = [
            threading.Thread(target=self._work, name=f"episode-worker-{i}", daemon=True)
            for i in range(workers)
        ]
        self._lock = threading.Lock()  # submit: the queued row and the queue entry go together

    @property
    def workers(self) -> int:
        return len(self._threads)

    @property
    def queued(self) -> int:
        return self._queue.qsize()

    def start(self) -> None:
        for thread in self._threads:
            thread.start()

    def stop(self, timeout: float = 30.0) -> None:
        """Finish the episodes in progress; the ones still queued fail when the server retires."""
        while True:  # drop what has not started
            try:
                self._queue.get_nowait()
            except queue.Empty:
                break
        for _ in self._threads:
            self._queue.put(None)
        for thread in self._threads:
            thread.join(timeout)

    def submit(
        self,
        task: str,
        variation: int,
        seed: int,
        instruction: str,
        max_steps: int = 25,
        force_code: int | None = None,
        run_id: int | None = None,
        notes: dict | None = None,
    ) -> int:
        with self._lock:
            if self.lease_lost.is_set():
                raise LeaseGoneError(
                    "this server lost its lease on the skill log (a peer found it silent and "
                    "failed its episodes): it takes no more episodes; restart it"
                )
            if self._queue.full():
                raise QueueFullError(f"{self._queue.maxsize} episodes are already queued; try again later")
            try:
                episode_id = self.store.create_episode(
                    task,
                    instruction,
                    "live",
                    variation=variation,
                    seed=seed,
                    run_id=run_id,
                    forced_code=force_code,
                    max_steps=max_steps,
                    notes=notes,
                    lease=self.lease,
                )
            except LeaseLostError:  # swept before the next beat could say so
                self.lease_lost.set()
                raise LeaseGoneError(
                    "this server lost its lease on the skill log (a peer found it silent and "
                    "failed its episodes): it takes no more episodes; restart it"
                ) from None
            self._queue.put_nowait(
                EpisodeJob(episode_id, task, variation, seed, instruction, max_steps, force_code)
            )
        return episode_id

    def _work(self) -> None:
        agent = sibling(self.agent)
        envs: dict[str, TaskEnv] = {}  # one simulator per task, reused across episodes
        try:
            while (job := self._queue.get()) is not None:
                try:
                    env = envs.get(job.task) or envs.setdefault(
                        job.task, TaskEnv(job.task, image_size=agent.config.model.image_size)
                    )
                    self._play(job, env, agent)
                except LeaseLostError:  # a peer failed it (this server was silent): its verdict stands
                    log.warning("episode %s is no longer this server's; left as its peer recorded it", job.id)
                except Exception as exc:  # this episode fails; the worker serves the next one
                    log.exception("episode %s crashed", job.id)
                    envs.pop(job.task, None)  # the simulator may be in a bad state
                    try:
                        self.store.finish_episode(
                            job.id,
                            success=False,
                            status="failed",
                            lease=self.lease,
                            failure=f"agent_error: {type(exc).__name__}: {exc}",
                        )
                    except LeaseLostError:
                        pass
        finally:
            for env in envs.values():
                env.close()

    def _play(self, job: EpisodeJob, env: TaskEnv, agent: Agent) -> None:
        if self.lease_lost.is_set():
            raise LeaseLostError(f"episode {job.id}: this server has lost its lease")
        self.store.start_episode(job.id, lease=self.lease)
        observation = env.reset(job.seed, job.variation)
        # The expert's first keyframe from this layout (its generator reads the scene, moves nothing).
        # Only step 0 gets it: after the agent's own moves the expert's plan no longer applies.
        first = next(iter(env.expert()), None)
        agent.reset()

        def record(t, observation, action, trace, step):
            expert = first.action if first is not None and t == 0 else None
            scene = scene_from_outputs(
                agent.last_outputs,
                agent.config.model,
                action,
                trace,
                expert=expert,
                title=f"episode {job.id}, step {t}",
            )
            self.store.add_step(
                job.id,
                t,
                trace.code,
                trace.forced,
                action.to_dict(),
                trace.confidences,
                trace.to_dict(),
                frames=frames_of(observation),
                phase=first.phase if expert is not None else None,
                scene=scene.to_bytes(),
                nearest=env.nearest_part(action.position)[0],  # after the step: where it ended
                lease=self.lease,
            )

        outcome = play(
            env, agent, observation, job.instruction, job.max_steps, on_step=record, force_code=job.force_code
        )
        final = outcome.observation if outcome.observation is not None else env.observe()
        self.store.add_frames(job.id, outcome.steps, frames_of(final), lease=self.lease)
        self.store.finish_episode(job.id, success=outcome.success, failure=outcome.failure, lease=self.lease)
