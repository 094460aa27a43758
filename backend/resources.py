"""The resources the service opens once at start (database, agent, episode workers, viewer)
and closes at shutdown; routers reach them through `routers.deps.services`."""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field
from pathlib import Path

from backend.runner import EpisodeRunner
from backend.service import Settings, load_agent, model_info, sibling
from db import Store
from model.agent import Agent

log = logging.getLogger(__name__)
SHIPPED_EVAL_LOG = "eval_episodes.jsonl"  # beside a shipped checkpoint: its evaluation rollouts


def seed_skill_log(store: Store, agent: Agent) -> int:
    """An empty database starts with the evaluation rollouts shipped beside the checkpoint,
    so the Skills page shows what the codes meant in evaluation from the first start."""
    log_path = Path(agent.source).parent / SHIPPED_EVAL_LOG if agent.trained_steps else None
    if log_path is None or not log_path.is_file() or store.count_episodes() > 0:
        return 0
    from backend.evaluation import AgentSpec, checkpoint_identity, log_to_store, read_episode_log

    results = read_episode_log(log_path)
    spec = AgentSpec("checkpoint", path=agent.source)
    count = log_to_store(store, results, spec, checkpoint_identity(agent.source), max_steps=25)
    log.info("seeded the skill log with %d evaluation episodes from %s", count, log_path)
    return count


@dataclass
class Services:
    """What the routers use; one per app, opened by the lifespan."""

    settings: Settings
    store: Store
    agent: Agent
    run_id: int
    runner: EpisodeRunner
    predictor: Agent  # its own history, used under `predict_lock`
    predict_lock: threading.Lock
    viewer: object | None  # backend.viewer.Viewer when enabled
    # step probes replay episodes in their own simulators: at most this many at once
    probe_slots: threading.BoundedSemaphore = field(default_factory=lambda: threading.BoundedSemaphore(2))

    @property
    def viewer_url(self) -> str | None:
        return self.viewer.url if self.viewer is not None else None


def open_services(settings: Settings) -> Services:
    store = Store(settings.db_url)
    interrupted = store.mark_interrupted()
    if interrupted:
        log.warning("%d episodes left unfinished by a previous server were marked failed", interrupted)
    agent = load_agent(settings)
    info = model_info(agent)
    run_id = store.ensure_run(f"serve:{agent.source}:{info['text_encoder']['fingerprint']}", agent.source, info)
    seed_skill_log(store, agent)
    runner = EpisodeRunner(store, agent, workers=settings.workers, max_queue=settings.max_queue)
    runner.start()
    view = None
    if settings.viewer:
        from backend.viewer import Viewer

        view = Viewer(host=settings.host, port=settings.viewer_port)
        view.start()
    return Services(settings, store, agent, run_id, runner, sibling(agent), threading.Lock(), view)


def close_services(services: Services) -> None:
    services.runner.stop()
    if services.viewer is not None:
        services.viewer.stop()
    services.store.close()
