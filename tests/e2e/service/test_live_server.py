"""Load through real HTTP: concurrent /predict calls and a queue of live episodes."""

from __future__ import annotations

import asyncio
import time
from concurrent.futures import ThreadPoolExecutor

import httpx

from backend.service.codec import encode_observation
from backend.service.live_server import running_server
from backend.service.settings import Settings
from db import Store
from sim.actions import Failure
from sim.env import TaskEnv


def test_50_concurrent_predicts_and_20_queued_episodes(tmp_path):
    url = f"sqlite:///{tmp_path / 'load.db'}"
    with TaskEnv("push_buttons", image_size=64) as env:
        observation = encode_observation(env.reset(seed=11))
    settings = Settings(db_url=url, untrained_config="tiny", viewer=False, workers=2, port=0)
    with running_server(settings) as base:

        async def predict_all() -> list[httpx.Response]:
            async with httpx.AsyncClient(base_url=base, timeout=300) as client:
                body = {"instruction": "push the red button", "observation": observation}
                return await asyncio.gather(*[client.post("/predict", json=body) for _ in range(50)])

        # a thread of its own: a session's browser tests (Playwright's sync API) keep a loop running in this one
        with ThreadPoolExecutor(1) as thread:
            replies = thread.submit(asyncio.run, predict_all()).result()
        assert [r.status_code for r in replies] == [200] * 50
        assert len({r.json()["id"] for r in replies}) == 50

        with httpx.Client(base_url=base, timeout=60) as client:
            ids = []
            for i in range(20):
                reply = client.post(
                    "/episodes", json={"instruction": "push the red button", "seed": i, "max_steps": 2}
                )
                assert reply.status_code == 202, reply.text
                ids.append(reply.json()["id"])
            deadline = time.monotonic() + 600
            while time.monotonic() < deadline:
                listed = client.get("/episodes", params={"source": "live", "limit": 50}).json()
                if (
                    all(item["status"] in ("finished", "failed") for item in listed["items"])
                    and listed["total"] == 20
                ):
                    break
                time.sleep(0.5)
            statuses = {item["id"]: item for item in listed["items"]}
    assert set(statuses) == set(ids)
    assert all(item["status"] == "finished" for item in statuses.values()), statuses
    # each ended one way: a success with no failure, or a failure that says why (2 steps: max_steps at most)
    for item in statuses.values():
        assert (item["success"], item["failure"]) == (True, None) or (
            item["success"] is False and item["failure"] in {failure.value for failure in Failure}
        ), item
    store = Store(url)
    assert store.count_predictions() == 50 and store.count_episodes(source="live") == 20
    store.close()
