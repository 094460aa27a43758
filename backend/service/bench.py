"""`experact bench api`: /predict latency (p50/p95, sequential and concurrent) and live
episodes per minute, over real HTTP against a server in this process."""

from __future__ import annotations

import asyncio
import time

import httpx
import numpy as np

from backend.service.codec import encode_observation
from backend.service.live_server import running_server
from backend.service.settings import Settings
from sim.env import TaskEnv


def _percentiles(ms: list[float]) -> dict:
    return {"p50": float(np.percentile(ms, 50)), "p95": float(np.percentile(ms, 95)), "n": len(ms)}


def run(
    settings: Settings, predicts: int = 50, concurrency: int = 10, episodes: int = 10, max_steps: int = 5
) -> dict:
    image_size = 64 if settings.untrained_config == "tiny" else 128
    with running_server(settings) as base:
        with httpx.Client(base_url=base, timeout=600) as client:
            health = client.get("/health").json()
            image_size = health["model"]["image_size"]
            with TaskEnv("open_drawer", image_size=image_size) as env:
                body = {
                    "instruction": "open the top drawer",
                    "observation": encode_observation(env.reset(seed=1)),
                }
            client.post("/predict", json=body)  # warm-up
            sequential = []
            for _ in range(predicts):
                start = time.perf_counter()
                client.post("/predict", json=body).raise_for_status()
                sequential.append((time.perf_counter() - start) * 1e3)

        async def concurrent() -> tuple[list[float], float]:
            limit = asyncio.Semaphore(concurrency)
            async with httpx.AsyncClient(base_url=base, timeout=600) as client:

                async def one() -> float:
                    async with limit:
                        start = time.perf_counter()
                        (await client.post("/predict", json=body)).raise_for_status()
                        return (time.perf_counter() - start) * 1e3

                start = time.perf_counter()
                times = await asyncio.gather(*[one() for _ in range(predicts)])
                return list(times), time.perf_counter() - start

        parallel, parallel_s = asyncio.run(concurrent())
        with httpx.Client(base_url=base, timeout=600) as client:
            start = time.perf_counter()
            ids = [
                client.post(
                    "/episodes",
                    json={"instruction": "open the top drawer", "seed": i, "max_steps": max_steps},
                ).json()["id"]
                for i in range(episodes)
            ]
            while True:
                rows = [client.get(f"/episodes/{i}").json() for i in ids]
                if all(r["status"] in ("finished", "failed") for r in rows):
                    break
                time.sleep(0.5)
            episodes_s = time.perf_counter() - start
    steps = sum(len(r["steps"]) for r in rows)
    return {
        "model": health["model"]["config"],
        "trained": health["model"]["trained"],
        "image_size": image_size,
        "predict_ms": _percentiles(sequential),
        "predict_concurrent_ms": {
            **_percentiles(parallel),
            "concurrency": concurrency,
            "per_second": predicts / parallel_s,
        },
        "episodes": {
            "count": episodes,
            "max_steps": max_steps,
            "steps": steps,
            "seconds": episodes_s,
            "per_minute": episodes / episodes_s * 60,
            "workers": settings.workers,
        },
    }
