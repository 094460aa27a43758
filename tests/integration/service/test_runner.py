"""Servers on one skill log: each owns the episodes it runs; a start fails only the episodes of
servers that are gone, and only once it has its port and its agent."""

from __future__ import annotations

import time
from datetime import timedelta

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import update

from backend.service.app import create_app
from backend.service.settings import Settings
from db import Store
from db.models import Server, utcnow
from tests.support.episodes import wait_status
from tests.support.live_log import a_running_episode_of_a_live_server


def settings(db_url: str) -> Settings:
    return Settings(db_url=db_url, untrained_config="tiny", viewer=False, workers=1)


def test_two_live_servers_on_one_log_leave_each_other_alone(db_url_any):
    """On SQLite and on a real PostgreSQL server: a lab's shared log."""
    db_url = db_url_any
    with TestClient(create_app(settings(db_url))) as first:
        episode = first.post(
            "/episodes",
            json={"instruction": "open the top drawer", "task": "open_drawer", "seed": 1, "max_steps": 12},
        ).json()["id"]
        wait_status(first, episode, ("running", "finished", "failed"))
        with TestClient(create_app(settings(db_url))) as second:
            assert second.get("/health").status_code == 200
            assert second.get(f"/episodes/{episode}").json()["failure"] != "server_restart"
            second_episode = second.post(
                "/episodes",
                json={"instruction": "turn the left tap", "task": "turn_tap", "seed": 2, "max_steps": 3},
            ).json()["id"]
            done = wait_status(first, episode, ("finished", "failed"))
            assert done["status"] == "finished" and done["finished_at"], done
            assert wait_status(second, second_episode, ("finished", "failed"))["status"] == "finished"
            # each sees both: one log
            assert {e["id"] for e in first.get("/episodes").json()["items"]} >= {episode, second_episode}
            steps = first.get(f"/episodes/{second_episode}").json()["steps"]
            assert steps and first.get(f"/episodes/{second_episode}/frames/0/front.png").status_code == 200
            codes = second.get("/skills").json()
            assert codes["codes"] and any(card["top_words"] for card in codes["codes"])


def test_a_start_fails_the_episodes_of_a_server_that_stopped_beating(tmp_path):
    db_url = f"sqlite:///{tmp_path / 'shared.db'}"
    server, episode = a_running_episode_of_a_live_server(db_url)
    store = Store(db_url)
    with store.engine.begin() as conn:  # its last beat a minute ago: killed, or its machine is gone
        conn.execute(
            update(Server)
            .where(Server.id == server.server_id)
            .values(heartbeat_at=utcnow() - timedelta(minutes=1))
        )
    store.close()
    with TestClient(create_app(settings(db_url))) as client:
        gone = client.get(f"/episodes/{episode}").json()
        assert gone["status"] == "failed" and gone["failure"] == "server_restart" and gone["finished_at"]
        assert gone["seconds"] is not None


def test_a_paused_server_cannot_undo_its_peers_verdict_and_says_it_lost_its_lease(db_url_any):
    """B runs an episode, then is silent past the limit (paused); C starts and fails B's episode;
    B resumes: its writes are refused (C's verdict stands), its /health is 503 lease_lost, and it
    refuses new episodes with a 503, never a 500. On SQLite and on a real PostgreSQL server."""
    from backend.service import resources

    db_url = db_url_any
    with TestClient(create_app(settings(db_url)), raise_server_exceptions=False) as b:
        services_b = b.app.state.services
        episode = b.post(
            "/episodes",
            json={"instruction": "open the top drawer", "task": "open_drawer", "seed": 1, "max_steps": 25},
        ).json()["id"]
        wait_status(b, episode, ("running", "finished", "failed"))
        services_b.heartbeat.stop()  # paused: no more beats, and its last one long ago
        store = Store(db_url)
        with store.engine.begin() as conn:
            conn.execute(
                update(Server)
                .where(Server.id == services_b.server_id)
                .values(heartbeat_at=utcnow() - timedelta(minutes=1))
            )
        store.close()
        with TestClient(create_app(settings(db_url))) as c:
            verdict = c.get(f"/episodes/{episode}").json()
            if verdict["status"] == "finished":
                pytest.skip("the episode ended before B was paused")  # 25 steps of an untrained agent: rare
            assert verdict["failure"] == "server_restart"
            resumed = resources.Heartbeat(
                services_b.store, services_b.lease, services_b.lease_lost, every_s=0.05
            )
            resumed.start()
            deadline = time.monotonic() + 10
            while not services_b.lease_lost.is_set() and time.monotonic() < deadline:
                time.sleep(0.05)
            health = b.get("/health")
            assert health.status_code == 503 and health.json()["status"] == "lease_lost"
            refused = b.post("/episodes", json={"instruction": "open the top drawer", "task": "open_drawer"})
            assert refused.status_code == 503 and "lost its lease" in refused.json()["detail"]
            time.sleep(1.0)  # B's worker tries its next step and is refused
            after = c.get(f"/episodes/{episode}").json()
            assert (after["status"], after["failure"]) == ("failed", "server_restart")
            assert c.get("/health").status_code == 200


def test_a_running_peer_fails_a_killed_servers_episodes_within_the_limit_and_a_beat(db_url_any, monkeypatch):
    from backend.service import resources

    monkeypatch.setattr(resources, "HEARTBEAT_S", 0.2)
    monkeypatch.setattr(resources, "STALE_AFTER_S", 1.0)
    db_url = db_url_any
    with TestClient(create_app(settings(db_url))) as peer:
        killed, episode = a_running_episode_of_a_live_server(db_url)  # it never beats again: killed
        store = Store(db_url)
        with store.engine.begin() as conn:
            conn.execute(update(Server).where(Server.id == killed.server_id).values(heartbeat_at=utcnow()))
        store.close()
        began = time.monotonic()
        gone = wait_status(peer, episode, ("failed",), timeout=10)
        assert time.monotonic() - began <= 1.0 + 0.2 + 1.0  # the limit, a beat, and the poll's slack
        assert gone["failure"] == "server_restart" and gone["seconds"] is not None and gone["seconds"] < 1.5
