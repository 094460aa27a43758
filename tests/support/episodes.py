"""Waiting on an episode the app runs in the background, through its HTTP API."""

import time


def wait_status(client, episode_id: int, wanted: tuple[str, ...], timeout: float = 240.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        episode = client.get(f"/episodes/{episode_id}").json()
        if episode["status"] in wanted:
            return episode
        time.sleep(0.2)
    raise AssertionError(f"episode {episode_id} never reached {wanted} in {timeout} s")


def wait_finished(client, episode_id: int, timeout: float = 180.0) -> dict:
    return wait_status(client, episode_id, ("finished", "failed"), timeout)
