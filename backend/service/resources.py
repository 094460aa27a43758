"""The resources the service opens once at start (database, agents, episode workers, viewer)
and closes at shutdown; routers reach them through `routers.deps.services`."""

from __future__ import annotations

import logging
import os
import socket
import threading
from dataclasses import dataclass, field
from pathlib import Path

from backend.service.runner import EpisodeRunner
from backend.service.settings import Settings, load_agents, model_info, sibling
from db import Lease, Store
from model.agent import Agent

log = logging.getLogger(__name__)
SHIPPED_EVAL_LOG = "eval_episodes.jsonl"  # beside a shipped checkpoint: its evaluation rollouts


def seed_skill_log(store: Store, agent: Agent) -> int:
    """An empty database starts with the evaluation rollouts shipped beside the checkpoint,
    so the Skills page shows what the codes meant in evaluation from the first start. With
    several agents, each one's are logged the first time its checkpoint is served."""
    log_path = Path(agent.source).parent / SHIPPED_EVAL_LOG if agent.trained_steps else None
    if log_path is None or not log_path.is_file():
        return 0
    from backend.evaluation.card import checkpoint_identity
    from backend.evaluation.rollout import AgentSpec, log_to_store, read_episode_log

    identity = checkpoint_identity(agent.source)
    if any(store.count_episodes(runs=(run,)) for run in store.runs_of_checkpoint(identity["sha256"])):
        return 0  # this checkpoint's episodes are in the log already
    results = read_episode_log(log_path)
    spec = AgentSpec("checkpoint", path=agent.source)
    count = log_to_store(store, results, spec, identity, max_steps=25)
    log.info("seeded the skill log with %d evaluation episodes from %s", count, log_path)
    return count


class UnknownAgentError(ValueError):
    """A request named an agent this server does not serve."""


@dataclass
class ServedAgent:
    """One agent of the server: its model, its run in the log (and every run of its checkpoint,
    served or evaluated, whose episodes are its own), its live-episode workers and its /predict
    copy with its own history (one call at a time, under `predict_lock`)."""

    name: str
    agent: Agent
    run_id: int
    runs: tuple[int, ...]
    runner: EpisodeRunner
    predictor: Agent
    predict_lock: threading.Lock = field(default_factory=threading.Lock)

    def info(self) -> dict:
        return {"name": self.name, **model_info(self.agent)}


@dataclass
class Services:
    """What the routers use; one per app, opened by the lifespan."""

    settings: Settings
    store: Store
    agents: dict[str, ServedAgent]  # in serving order: the first is the default
    viewer: object | None  # backend.service.viewer.Viewer when enabled
    # step probes replay episodes in their own simulators: at most this many at once
    probe_slots: threading.BoundedSemaphore = field(default_factory=lambda: threading.BoundedSemaphore(2))
    lease: Lease | None = None  # this server's row in the log's servers table and its token
    heartbeat: Heartbeat | None = None
    lease_lost: threading.Event = field(default_factory=threading.Event)  # a peer swept this server as gone

    @property
    def server_id(self) -> int | None:
        return self.lease.server_id if self.lease is not None else None

    @property
    def default(self) -> ServedAgent:
        return next(iter(self.agents.values()))

    def served(self, name: str | None = None) -> ServedAgent:
        """The agent called `name` (None: the default); UnknownAgentError names the known ones."""
        if name is None:
            return self.default
        if name not in self.agents:
            raise UnknownAgentError(f"no agent {name!r} on this server; agents: {', '.join(self.agents)}")
        return self.agents[name]

    def agent_of_run(self, run_id: int | None) -> ServedAgent | None:
        """The served agent whose episode (or prediction) this run logged, if any."""
        return next((served for served in self.agents.values() if run_id in served.runs), None)

    @property
    def viewer_url(self) -> str | None:
        return self.viewer.url if self.viewer is not None else None


def _serve(
    store: Store, settings: Settings, name: str, agent: Agent, lease: Lease, lease_lost: threading.Event
) -> ServedAgent:
    info = model_info(agent)
    identity = dict(info)
    if agent.trained_steps:  # its checkpoint file's hash ties this run to the checkpoint's evaluation runs
        from sim.files import file_sha256

        identity["sha256"] = file_sha256(agent.source)
    run_id = store.ensure_run(
        f"serve:{agent.source}:{info['text_encoder']['fingerprint']}", agent.source, identity
    )
    seed_skill_log(store, agent)
    runs = (run_id, *store.runs_of_checkpoint(identity["sha256"])) if "sha256" in identity else (run_id,)
    runner = EpisodeRunner(
        store,
        agent,
        workers=settings.workers,
        max_queue=settings.max_queue,
        lease=lease,
        lease_lost=lease_lost,
    )
    runner.start()
    return ServedAgent(name, agent, run_id, tuple(sorted(set(runs))), runner, sibling(agent))


def open_services(settings: Settings, agents: dict[str, Agent] | None = None) -> Services:
    """Everything a server needs, in an order that harms no one if a step fails: the agents load
    before this server registers, and only then are the episodes of servers that are gone (no
    heartbeat for STALE_AFTER_S) failed; a live server's are never touched."""
    store = Store(settings.db_url)
    try:
        agents = agents or load_agents(settings)
    except BaseException:
        store.close()
        raise
    lease = store.register_server(socket.gethostname(), os.getpid())
    lease_lost = threading.Event()
    heartbeat = Heartbeat(store, lease, lease_lost, every_s=HEARTBEAT_S, stale_after_s=STALE_AFTER_S)
    interrupted = store.mark_interrupted(lease, STALE_AFTER_S)
    if interrupted:
        log.warning("%d episodes left unfinished by a server that is gone were marked failed", interrupted)
    heartbeat.start()
    served = {name: _serve(store, settings, name, agent, lease, lease_lost) for name, agent in agents.items()}
    from backend.service import instructions

    # the phrasings' sentence features for task=auto, off the request path (seconds on a CPU)
    for agent in {id(agent.encoder): agent for agent in agents.values()}.values():
        threading.Thread(
            target=instructions.warm, args=(agent.encoder,), name="match-warm", daemon=True
        ).start()
    view = None
    if settings.viewer:
        from backend.service.viewer import Viewer

        # Viser has no authentication: off loopback anyone could watch, so the viewer stays on
        # loopback whatever the API binds (the banner says so).
        view = Viewer(host=LOOPBACK, port=settings.viewer_port)
        view.start()
    return Services(settings, store, served, view, lease=lease, heartbeat=heartbeat, lease_lost=lease_lost)


def close_services(services: Services) -> None:
    for served in services.agents.values():
        served.runner.stop()
    if services.viewer is not None:
        services.viewer.stop()
    if services.heartbeat is not None:
        services.heartbeat.stop()
    if services.lease is not None:
        services.store.retire_server(services.lease)
    services.store.close()


LOOPBACK = "127.0.0.1"
HEARTBEAT_S = 5.0
STALE_AFTER_S = 30.0  # six missed beats: the server is gone (killed, or its machine is)


class Heartbeat:
    """A daemon thread that tells the log this server still lives, every HEARTBEAT_S, and fails the
    unfinished episodes of peers silent for STALE_AFTER_S (so a killed server's episodes end within
    the limit and a beat, whoever starts next). A beat that finds this server's own lease gone (a peer
    swept it while it was paused) sets `lost`: the server then takes no more work and says so."""

    def __init__(
        self,
        store: Store,
        lease: Lease,
        lost: threading.Event,
        every_s: float = HEARTBEAT_S,
        stale_after_s: float = STALE_AFTER_S,
    ):
        self.store, self.lease, self.lost, self.every_s, self.stale_after_s = (
            store,
            lease,
            lost,
            every_s,
            stale_after_s,
        )
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="server-heartbeat", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(10)

    def _run(self) -> None:
        while not self._stop.wait(self.every_s) and not self.lost.is_set():
            try:
                if not self.store.beat(self.lease):
                    log.error(
                        "server %d lost its lease: a peer found it silent and failed its episodes; it takes "
                        "no more work",
                        self.lease.server_id,
                    )
                    self.lost.set()
                    return
                swept = self.store.mark_interrupted(self.lease, self.stale_after_s)
                if swept:
                    log.warning("%d episodes of a silent peer were marked failed", swept)
            except Exception:  # a database hiccup: the next beat tries again
                log.warning("heartbeat of server %d failed", self.lease.server_id, exc_info=True)
