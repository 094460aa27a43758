"""A skill log that a live server elsewhere writes to, for the runner's tests of every tier."""

from db import Store


def a_running_episode_of_a_live_server(db_url: str) -> tuple[int, int]:
    store = Store(db_url)
    server = store.register_server("elsewhere", 4242)
    episode = store.create_episode("open_drawer", "open the top drawer", "live", server_id=server.server_id)
    store.start_episode(episode, lease=server)
    store.close()
    return server, episode


def status_of(db_url: str, episode: int) -> str:
    store = Store(db_url)
    try:
        return store.get_episode(episode, with_steps=False)["status"]
    finally:
        store.close()
