"""The HTTP API through the real app (FastAPI TestClient) against a real SQLite file, with a
small randomly initialised agent (the `tiny` config: 64 x 64 images)."""

from __future__ import annotations

import base64
import json

import numpy as np
import pytest
from fastapi.testclient import TestClient

from backend.service.app import create_app
from backend.service.codec import encode_depth, encode_observation, encode_rgb
from backend.service.settings import Settings
from db import Store
from sim.actions import Failure
from sim.env import TaskEnv
from sim.tasks import PHASES
from tests.support.episodes import wait_finished


@pytest.fixture(scope="module")
def db_url(tmp_path_factory):
    return f"sqlite:///{tmp_path_factory.mktemp('api') / 'experact.db'}"


@pytest.fixture(scope="module")
def client(db_url):
    app = create_app(Settings(db_url=db_url, untrained_config="tiny", viewer=False, workers=2))
    with TestClient(app) as client:
        yield client


@pytest.fixture(scope="module")
def observation():
    with TaskEnv("open_drawer", image_size=64) as env:
        return env.reset(seed=5)


@pytest.fixture(scope="module")
def observation_json(observation):
    return encode_observation(observation)


def predictions(db_url) -> int:
    store = Store(db_url)
    try:
        return store.count_predictions()
    finally:
        store.close()


def test_health_says_untrained_and_names_the_model(client):
    health = client.get("/health").json()
    assert health["status"] == "ok"
    model = health["model"]
    assert model["trained"] is False and model["source"].startswith("untrained")
    assert model["config"].startswith("tiny") and model["codebook_size"] == 8 and model["image_size"] == 64
    assert model["text_encoder"]["fingerprint"]
    assert health["database"]["kind"] == "sqlite" and health["auth_required"] is False
    assert client.get("/docs").status_code == 200


def test_episodes_is_the_list_for_the_api_and_the_page_for_a_browser(client):
    listed = client.get("/episodes", params={"limit": 1})
    assert listed.headers["content-type"] == "application/json" and "items" in listed.json()
    assert client.get("/episodes", headers={"Accept": "application/json"}).json()["total"] >= 0
    navigated = client.get("/episodes", headers={"Accept": "text/html,application/xhtml+xml,*/*;q=0.8"})
    assert navigated.headers["content-type"].startswith("text/html") and "<title>" in navigated.text
    moved = client.get("/history?episode=3&t=1", follow_redirects=False)
    assert moved.status_code == 308 and moved.headers["location"] == "/episodes?episode=3&t=1"


def test_tasks_lists_the_eight(client):
    tasks = client.get("/tasks").json()
    assert len(tasks) == 8 and tasks[0]["name"] == "open_drawer"
    assert tasks[0]["instructions"][2] == "open the top drawer"


def test_predict_answers_and_logs(client, db_url, observation_json):
    before = predictions(db_url)
    reply = client.post(
        "/predict", json={"instruction": "open the top drawer", "observation": observation_json}
    )
    assert reply.status_code == 200, reply.text
    body = reply.json()
    assert len(body["action"]["position"]) == 3 and len(body["action"]["quaternion"]) == 4
    assert 0 <= body["skill_code"] < 8 and body["trace"]["code"] == body["skill_code"]
    assert body["timing_ms"]["total"] >= body["timing_ms"]["act"] > 0
    assert predictions(db_url) == before + 1


def test_predict_accepts_png16_depth_and_forced_codes(client, observation):
    obs = encode_observation(observation, depth_encoding="png16_mm")
    body = client.post(
        "/predict", json={"instruction": "open the top drawer", "observation": obs, "force_code": 3}
    ).json()
    assert body["skill_code"] == 3 and body["trace"]["forced"] is True


def test_what_if_forces_every_code_and_agrees_with_predict(client, db_url, observation_json):
    before = predictions(db_url)
    reply = client.post(
        "/predict/what-if", json={"instruction": "open the top drawer", "observation": observation_json}
    )
    assert reply.status_code == 200, reply.text
    probe = reply.json()
    assert [row["code"] for row in probe["codes"]] == list(range(8)) and predictions(db_url) == before
    own = next(row for row in probe["codes"] if row["code"] == probe["own"]["code"])
    assert own["translation_m"] == 0.0 and own["rotation_deg"] < 1e-3 and own["gripper_flip"] is False
    for code in (0, 5):
        direct = client.post(
            "/predict",
            json={"instruction": "open the top drawer", "observation": observation_json, "force_code": code},
        ).json()
        row = probe["codes"][code]
        assert np.allclose(direct["action"]["position"], row["action"]["position"])
        assert direct["action"]["gripper_open"] == row["action"]["gripper_open"]
        delta = np.linalg.norm(np.subtract(row["action"]["position"], probe["own"]["action"]["position"]))
        assert abs(delta - row["translation_m"]) < 1e-6


def test_word_attribution_drops_and_swaps_words_consistently(client, db_url, observation_json):
    before = predictions(db_url)
    reply = client.post(
        "/predict/words", json={"instruction": "open the top drawer", "observation": observation_json}
    )
    assert reply.status_code == 200, reply.text
    result = reply.json()
    changes = {(v["word"], v["change"]) for v in result["variants"]}
    assert ("top", "dropped") in changes and ("top", "swapped for bottom") in changes
    assert ("drawer", "dropped") in changes and predictions(db_url) == before
    swapped = next(v for v in result["variants"] if v["change"] == "swapped for bottom")
    assert swapped["instruction"] == "open the bottom drawer"
    direct = client.post(
        "/predict", json={"instruction": "open the bottom drawer", "observation": observation_json}
    ).json()
    assert direct["skill_code"] == swapped["code"]
    assert np.allclose(direct["action"]["position"], swapped["action"]["position"])
    assert swapped["code_changed"] == (swapped["code"] != result["code"])


def _with(observation_json, mutate):
    obs = json.loads(json.dumps(observation_json))
    mutate(obs)
    return obs


def test_predict_bad_input_is_refused_clearly_and_logs_nothing(client, db_url, observation_json):
    before = predictions(db_url)
    nan = base64.b64encode(np.full(64 * 64, np.nan, dtype="<f4").tobytes()).decode()
    big = np.zeros((32, 32, 3), np.uint8)
    small_depth = encode_depth(np.ones((32, 32), np.float32))

    cases = {
        "malformed json": dict(
            content=b'{"instruction": "open', headers={"content-type": "application/json"}
        ),
        "empty instruction": dict(json={"instruction": "  ", "observation": observation_json}),
        "10,000 characters": dict(json={"instruction": "open " * 2000, "observation": observation_json}),
        "code out of range": dict(
            json={"instruction": "open the drawer", "observation": observation_json, "force_code": 8}
        ),
        "nan depth": dict(
            json={
                "instruction": "open the drawer",
                "observation": _with(
                    observation_json, lambda o: o["cameras"]["front"]["depth"].update(data=nan)
                ),
            }
        ),
        "wrong image size": dict(
            json={
                "instruction": "open the drawer",
                "observation": _with(
                    observation_json,
                    lambda o: o["cameras"]["wrist"].update(rgb_png=encode_rgb(big), depth=small_depth),
                ),
            }
        ),
        "depth unlike rgb": dict(
            json={
                "instruction": "open the drawer",
                "observation": _with(
                    observation_json, lambda o: o["cameras"]["wrist"].update(depth=small_depth)
                ),
            }
        ),
        "not a png": dict(
            json={
                "instruction": "open the drawer",
                "observation": _with(
                    observation_json,
                    lambda o: o["cameras"]["wrist"].update(rgb_png=base64.b64encode(b"GIF89a").decode()),
                ),
            }
        ),
        "missing camera": dict(
            json={
                "instruction": "open the drawer",
                "observation": _with(observation_json, lambda o: o["cameras"].pop("wrist")),
            }
        ),
    }
    expected = {
        "nan depth": "non-finite",
        "wrong image size": "64 x 64",
        "not a png": "PNG",
        "code out of range": "out of range",
        "empty instruction": "empty",
        "10,000 characters": "at most",
        "missing camera": "cameras",
        "depth unlike rgb": "depth map",
    }
    for name, request in cases.items():
        reply = client.post("/predict", **request)
        assert 400 <= reply.status_code < 500, (name, reply.status_code, reply.text)
        if name in expected:
            assert expected[name] in reply.text, (name, reply.text)
    oversized = client.post(
        "/predict", content=b"x" * (17 * 1024 * 1024), headers={"content-type": "application/json"}
    )
    assert oversized.status_code == 413 and "larger than" in oversized.json()["detail"]
    assert predictions(db_url) == before
    assert client.get("/health").status_code == 200


def test_live_episode_runs_streams_and_fills_the_skill_log(client):
    reply = client.post(
        "/episodes", json={"instruction": "open the top drawer", "task": "auto", "seed": 7, "max_steps": 4}
    )
    assert reply.status_code == 202, reply.text
    queued = reply.json()
    assert (queued["task"], queued["variation"], queued["seed"]) == ("open_drawer", 2, 7)
    with client.stream("GET", f"/episodes/{queued['id']}/events") as stream:
        lines = list(stream.iter_lines())
    events = [line.split(": ", 1)[1] for line in lines if line.startswith("event: ")]
    done = json.loads([line for line in lines if line.startswith("data: ")][-1].split(": ", 1)[1])
    assert events[-1] == "done" and "step" in events
    episode = wait_finished(client, queued["id"])
    assert episode["status"] == "finished" and 1 <= len(episode["steps"]) <= 4
    assert (done["status"], done["success"], done["failure"]) == (
        "finished",
        episode["success"],
        episode["failure"],
    )
    if episode["success"]:  # a success names no failure; anything else says why it ended
        assert episode["success"] is True and episode["failure"] is None
    else:
        assert episode["success"] is False and episode["failure"] in {failure.value for failure in Failure}
        assert episode["failure"] != "max_steps" or len(episode["steps"]) == 4  # ran out only at the limit
    assert len(episode["steps"]) == events.count("step")
    first = episode["steps"][0]
    assert 0 <= first["skill_code"] < 8
    assert first["phase"] in PHASES  # the expert's first phase from this layout (the viewer shows its pose)
    frame = client.get(first["frame_url"])
    assert frame.status_code == 200 and frame.content[:8] == b"\x89PNG\r\n\x1a\n"
    assert client.get(episode["final_frame_url"]).status_code == 200
    assert client.get(f"/episodes/{queued['id']}/frames/0/wrist.png").status_code == 200

    listed = client.get("/episodes", params={"task": "open_drawer", "source": "live"}).json()
    assert listed["total"] >= 1 and listed["items"][0]["id"] == queued["id"]
    assert client.get("/episodes", params={"task": "turn_tap"}).json()["total"] == 0

    skills = client.get("/skills").json()
    used = {row["code"] for row in skills["codes"]}
    assert first["skill_code"] in used
    row = next(r for r in skills["codes"] if r["code"] == first["skill_code"])
    assert {"open", "top", "drawer"} <= {word for word, _ in row["top_words"]}
    assert row["tasks"]["open_drawer"] >= 1 and "open the top drawer" in row["examples"]
    assert "open the top drawer" in row["examples_by_task"]["open_drawer"]  # examples from its own top tasks
    usage = row["usage"]  # what the code's steps were: they are this episode's steps with that code
    mine = [step for step in done["steps"] if step["skill_code"] == first["skill_code"]]
    assert (
        usage["steps"] >= len(mine) >= 1
        and usage["episodes"] >= 1
        and sum(usage["phases"].values()) == usage["steps"]
    )
    assert sum(usage["step_index"].values()) == usage["steps"] and 0 <= usage["closes_gripper"] <= 1
    cloud = client.get(f"/skills/{first['skill_code']}/wordcloud.png", params={"weighting": "count"})
    assert cloud.status_code == 200 and cloud.headers["content-type"] == "image/png"
    assert (
        "<svg"
        in client.get(f"/skills/{first['skill_code']}/wordcloud.svg", params={"weighting": "count"}).text
    )
    assert (
        client.get(f"/skills/{first['skill_code']}/wordcloud.png", params={"weighting": "size"}).status_code
        == 422
    )
    matrix = client.get("/skills/matrix").json()
    assert "drawer" in matrix["words"]["rows"] and matrix["tasks"]["rows"] == ["open_drawer"]
    for table in (matrix["words"], matrix["tasks"]):  # every code and row once, in the clustered order
        assert sorted(table["codes"]) == sorted(int(c["code"]) for c in skills["codes"])
        assert len(table["counts"]) == len(table["rows"]) and all(
            len(r) == len(table["codes"]) for r in table["counts"]
        )
    words = client.get("/skills").json()["codes"]
    counted = {(row["code"], w): n for row in words for w, n in row["top_words"]}
    for i, word in enumerate(matrix["words"]["rows"]):
        for j, code in enumerate(matrix["words"]["codes"]):
            if (code, word) in counted:
                assert matrix["words"]["counts"][i][j] == counted[code, word]
    for kind in ("words", "tasks"):
        assert client.get(f"/skills/matrix/{kind}.png").headers["content-type"] == "image/png"
    book = client.get("/skills/codebook").json()["codes"]  # every code, at its 2D point, with its uses
    assert [row["code"] for row in book] == list(range(8))
    assert {row["code"]: row["uses"] for row in book}[first["skill_code"]] == row["count"]
    assert client.get("/skills/codebook.png").content[:8] == b"\x89PNG\r\n\x1a\n"
    unused = next(code for code in range(8) if code not in used) if len(used) < 8 else None
    if unused is not None:
        assert client.get(f"/skills/{unused}/wordcloud.png").status_code == 404
    assert "out of range" in client.get("/skills/8/wordcloud.png").json()["detail"]
    assert (
        "experact analyze" in client.get("/skills/analysis").json()["detail"]
    )  # none for an untrained agent
    assert client.get("/skills/analysis/phase.png").status_code == 404


def test_forced_code_reaches_every_step(client):
    reply = client.post(
        "/episodes",
        json={
            "instruction": "turn the left tap",
            "task": "turn_tap",
            "seed": 3,
            "max_steps": 2,
            "force_code": 5,
        },
    )
    episode = wait_finished(client, reply.json()["id"])
    assert episode["forced_code"] == 5
    assert all(step["skill_code"] == 5 and step["forced"] for step in episode["steps"])


def test_episode_bad_input(client):
    def post(**body):
        return client.post("/episodes", json={"instruction": "open the top drawer", **body})

    assert "unknown task" in post(task="fly_away").json()["detail"]
    assert "out of range" in post(force_code=99).json()["detail"]
    assert post(variation=7, task="open_drawer").status_code == 422
    assert post(max_steps=0).status_code == 422
    assert "names a task" in client.post("/episodes", json={"instruction": "zzz qqq"}).json()["detail"]
    assert client.post("/episodes", json={"instruction": ""}).status_code == 422
    assert client.get("/episodes/999999").status_code == 404
    assert client.get("/episodes/999999/events").status_code == 404
    assert client.get("/episodes/1/frames/0/..%2F..%2Fetc.png").status_code == 404
    assert client.get("/episodes", params={"status": "bogus"}).status_code == 422


def test_non_loopback_bind_needs_a_token_and_mutations_carry_it(tmp_path, observation_json):
    with pytest.raises(ValueError, match="EXPERACT_API_TOKEN"):
        create_app(Settings(host="0.0.0.0", db_url=f"sqlite:///{tmp_path / 'a.db'}", untrained_config="tiny"))
    app = create_app(
        Settings(
            host="0.0.0.0",
            api_token="s3cret",
            db_url=f"sqlite:///{tmp_path / 'b.db'}",
            untrained_config="tiny",
            viewer=False,
            workers=1,
        )
    )
    body = {"instruction": "open the top drawer", "observation": observation_json}
    with TestClient(app) as client:
        assert client.get("/health").json()["auth_required"] is True
        assert client.post("/predict", json=body).status_code == 401
        assert (
            client.post("/predict", json=body, headers={"Authorization": "Bearer wrong"}).status_code == 401
        )
        assert (
            client.post("/predict", json=body, headers={"Authorization": "Bearer s3cret"}).status_code == 200
        )
        assert client.post("/episodes", json={"instruction": "open the top drawer"}).status_code == 401


def test_a_restart_marks_unfinished_episodes_failed(tmp_path):
    url = f"sqlite:///{tmp_path / 'restart.db'}"
    store = Store(url)
    episode_id = store.create_episode("open_drawer", "open the top drawer", "live", variation=2, seed=1)
    store.close()
    with TestClient(
        create_app(Settings(db_url=url, untrained_config="tiny", viewer=False, workers=1))
    ) as client:
        episode = client.get(f"/episodes/{episode_id}").json()
    assert episode["status"] == "failed" and episode["failure"] == "server_restart"


def test_a_step_probe_replays_the_episode_to_the_logged_state(client, db_url):
    """Probing step t rebuilds it by replaying the logged actions: the camera image matches
    the logged one, every code and word variant is reported, and at step 0 the probe agrees
    with a direct /predict on the same observation."""
    from backend.service.codec import png_bytes

    store = Store(db_url)  # an episode of the scripted expert's actions, logged as evaluation would
    with TaskEnv("open_drawer", image_size=64) as env:
        observation = first = env.reset(seed=11, variation=1)
        episode_id = store.create_episode(
            "open_drawer", "open the middle drawer", "eval", variation=1, seed=11
        )
        store.start_episode(episode_id)
        for t, waypoint in zip(range(3), env.expert()):
            frames = {name: png_bytes(frame.rgb) for name, frame in observation.cameras.items()}
            store.add_step(
                episode_id,
                t,
                None,
                False,
                waypoint.action.to_dict(),
                {},
                {},
                frames=frames,
                phase=waypoint.phase,
            )
            observation = env.step(waypoint.action).observation
        store.finish_episode(episode_id, success=False, failure="max_steps")
    store.close()

    answer = client.post(f"/episodes/{episode_id}/steps/2/probe")
    assert answer.status_code == 200, answer.text
    probe = answer.json()
    assert probe["replay"]["matches_log"] is True and probe["replay"]["mean_abs_difference"] == 0.0
    own = probe["what_if"]["own"]
    rows = probe["what_if"]["codes"]
    assert [row["code"] for row in rows] == list(range(8))
    assert rows[own["code"]]["translation_m"] < 1e-6 and not rows[own["code"]]["gripper_flip"]
    words = probe["words"]  # the same history, so the same code as the what-if's own
    assert words["code"] == own["code"] and words["instruction"] == "open the middle drawer"
    assert {"dropped", "swapped for top"} <= {
        row["change"] for row in words["variants"] if row["word"] == "middle"
    }
    # each answer says where it ends and how it moved, and each probe has its reading
    assert own["nearest"] and own["nearest_before"] and rows[own["code"]]["move"] == "in place"
    assert all(row["nearest"] and row["move"] for row in rows + words["variants"])
    for reading, rows_read in ((probe["what_if"]["reading"], rows), (words["reading"], words["variants"])):
        moved = [
            r for r in rows_read if r["translation_m"] > 0.05 or r["rotation_deg"] > 15 or r["gripper_flip"]
        ]
        assert reading.split(" here:")[0].endswith(
            ("decides", "decide")
            if moved
            else ("matters little", "matter little", "barely matters", "barely matter")
        )
        if moved:
            assert f"{len(moved)} of {len(rows_read)}" in reading
        # the reading names the largest change in the table's own numbers
        biggest = max(
            rows_read,
            key=lambda r: (r["gripper_flip"], max(r["translation_m"] / 0.05, r["rotation_deg"] / 15)),
        )
        assert (
            f"changes it most: {biggest['translation_m'] * 100:.1f} cm, {biggest['rotation_deg']:.0f} degrees"
            in reading
        )

    at_start = client.post(f"/episodes/{episode_id}/steps/0/probe").json()
    direct = client.post(
        "/predict", json={"observation": encode_observation(first), "instruction": "open the middle drawer"}
    ).json()
    assert at_start["what_if"]["own"]["code"] == direct["skill_code"]
    assert np.allclose(
        at_start["what_if"]["own"]["action"]["position"], direct["action"]["position"], atol=1e-5
    )

    assert "not step 3" in client.post(f"/episodes/{episode_id}/steps/3/probe").json()["detail"]
    assert client.post("/episodes/999999/steps/0/probe").status_code == 404


def test_a_logged_step_comes_back_as_a_ready_predict_body(client):
    reply = client.post(
        "/episodes",
        json={"instruction": "open the middle drawer", "task": "open_drawer", "seed": 11, "max_steps": 2},
    )
    episode = wait_finished(client, reply.json()["id"])
    body = client.get(f"/episodes/{episode['id']}/steps/0/request")
    assert body.status_code == 200 and body.headers["x-replay-matches-log"] == "true"
    assert "episode-" in body.headers["content-disposition"]
    request = body.json()
    assert request["instruction"] == "open the middle drawer"
    answer = client.post("/predict", json=request)
    assert answer.status_code == 200, answer.text
    # /predict has no history, as at step 0: the same action the episode logged there
    assert answer.json()["action"]["position"] == pytest.approx(
        episode["steps"][0]["action"]["position"], abs=1e-6
    )
    assert (
        client.get(f"/episodes/{episode['id']}/steps/{len(episode['steps']) + 5}/request").status_code == 422
    )


def first_activity(client) -> dict:
    """The first `activity` event of GET /events (the stream is then closed)."""
    with client.stream("GET", "/events") as response:
        assert response.status_code == 200 and response.headers["content-type"].startswith(
            "text/event-stream"
        )
        event = None
        for line in response.iter_lines():
            if line.startswith("event: "):
                event = line.removeprefix("event: ")
            elif line.startswith("data: ") and event == "activity":
                return json.loads(line.removeprefix("data: "))
    raise AssertionError("no activity event")


def test_events_stream_what_the_log_holds_and_follow_a_new_episode(client):
    before = first_activity(client)
    assert set(before) == {"episodes", "running", "queued", "steps", "server_queued", "workers"}
    assert before["workers"] == 2 and before["episodes"] == client.get("/episodes").json()["total"]
    queued = client.post(
        "/episodes", json={"instruction": "open the top drawer", "task": "auto", "max_steps": 2}
    )
    assert queued.status_code == 202
    wait_finished(client, queued.json()["id"])
    after = first_activity(client)
    assert after["episodes"] == before["episodes"] + 1 and after["steps"] > before["steps"]
    assert after["running"] == after["queued"] == after["server_queued"] == 0
