"""The resources the service opens once at start (database, agent, episode workers, viewer)
and closes at shutdown; routers reach them through `routers.deps.services`."""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass

from backend.runner import EpisodeRunner
from backend.service import Settings, load_agent, model_info, sibling
from db import Store
from model.agent import Agent

log = logging.getLogger(__name__)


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
