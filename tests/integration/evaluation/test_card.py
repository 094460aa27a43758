"""The agents that ship under checkpoints/ (checkpoints/default the default): each loads, is what
its model card says and seeds an empty database with its evaluation rollouts; the default acts in
an episode end to end."""

from __future__ import annotations

import json
import time

from fastapi.testclient import TestClient

from backend.evaluation.card import decoding_in
from backend.service.app import create_app
from backend.service.settings import DEFAULT_CHECKPOINT, Settings, agent_names, checkpoint_paths, public_path
from model.agent import Agent
from model.checkpoint import load_checkpoint
from model.config import Config
from model.text import load_text_encoder
from sim.actions import Failure

SHIPPED = checkpoint_paths(Settings())  # every checkpoints/*/checkpoint.pt but wip-*, default first
NAMES = agent_names(SHIPPED)


def shipped_agent(path) -> tuple[dict, Agent]:
    """The card beside a shipped checkpoint, and the agent, checked against each other."""
    card = json.loads((path.parent / "card.json").read_text())
    state = load_checkpoint(path)
    assert (
        state["config"]["name"] == card["config"] and state["provenance"]["steps"] == card["training_steps"]
    )
    assert "optimizer" not in state and path.stat().st_size < 50e6
    encoder = load_text_encoder(Config.from_dict(state["config"]).model, state["text_encoder"])
    assert state["text_encoder"].get("features", "tower") == encoder.identity.features == "tower"
    assert state["text_encoder"]["fingerprint"] == card["text_encoder"]["fingerprint"]
    encoder.check(state["text_encoder"])  # the same encoder, within float noise across machines
    agent = Agent.load(path, encoder=encoder)
    assert agent.trained_steps == card["training_steps"] and agent.codebook_size == 20
    return card, agent


def test_shipped_checkpoints_match_their_cards_and_the_default_runs_an_episode(tmp_path):
    assert SHIPPED[0] == DEFAULT_CHECKPOINT and NAMES[0] == "default"
    shipped = {name: shipped_agent(path) for name, path in zip(NAMES, SHIPPED)}

    url = f"sqlite:///{tmp_path / 'shipped.db'}"
    with TestClient(create_app(Settings(db_url=url, viewer=False, workers=1))) as client:
        health = client.get("/health").json()
        assert health["model"]["trained"] and health["model"]["source"] == public_path(
            str(DEFAULT_CHECKPOINT)
        )
        # the default agent reads its words through a pretrained encoder, its weights checked by hash
        encoder = health["model"]["text_encoder"]
        assert encoder["source"].startswith("package:") and len(encoder["weights_sha256"]) == 64, encoder
        assert health["agents"] == NAMES
        for name, (card, agent) in shipped.items():
            served = next(a for a in client.get("/agents").json() if a["name"] == name)
            # the server reads the heatmap as the evaluation that the card reports did
            assert served["decoding"] == agent.decoding.to_dict() == decoding_in(card["evaluation"])
            evaluated = client.get("/episodes", params={"source": "eval", "agent": name, "limit": 1}).json()
            assert evaluated["total"] == card["evaluation"]["episodes"]
            assert client.get("/skills", params={"agent": name}).json()["codes"], (
                "the Skills page starts filled from the evaluation"
            )
            analysis = client.get("/skills/analysis", params={"agent": name}).json()
            assert {"task", "variation", "phase"} <= set(analysis["alignment"]) and analysis[
                "codebook_size"
            ] == 20
            assert client.get(analysis["image_urls"]["phase"]).headers["content-type"] == "image/png"
        reply = client.post(
            "/episodes", json={"instruction": "take the steak off the grill", "seed": 3, "max_steps": 3}
        )
        assert reply.status_code == 202 and reply.json()["task"] == "meat_off_grill"
        episode_id = reply.json()["id"]
        for _ in range(600):
            episode = client.get(f"/episodes/{episode_id}").json()
            if episode["status"] in ("finished", "failed"):
                break
            time.sleep(0.25)
    assert episode["status"] == "finished" and 1 <= len(episode["steps"]) <= 3
    # a success names no failure; anything else says why it ended
    assert (episode["success"], episode["failure"]) == (True, None) or (
        episode["success"] is False and episode["failure"] in {failure.value for failure in Failure}
    ), episode


def test_the_example_request_in_the_docs_is_current_and_the_shipped_agent_answers_it(tmp_path):
    import runpy
    import shutil

    example = DEFAULT_CHECKPOINT.parents[2] / "docs" / "examples" / "predict-request.json"
    script = example.with_name("make_predict_request.py")
    shutil.copy(script, tmp_path / script.name)  # made again beside a copy of its script: the same bytes
    runpy.run_path(str(tmp_path / script.name), run_name="__main__")
    assert (tmp_path / example.name).read_bytes() == example.read_bytes()
    url = f"sqlite:///{tmp_path / 'example.db'}"
    with TestClient(create_app(Settings(db_url=url, viewer=False, workers=1))) as client:
        answer = client.post(
            "/predict", content=example.read_bytes(), headers={"Content-Type": "application/json"}
        )
        assert answer.status_code == 200, answer.text
        assert len(answer.json()["action"]["position"]) == 3


def test_each_shipped_agent_acts_again_as_its_evaluation_log_says():
    """The first steps of each agent's first logged evaluation episode, played again from its file
    as it is now (whatever layout it was saved in): the same codes and the same actions."""
    from backend.evaluation.rollout import AgentSpec, read_episode_log, run_episode

    for path in SHIPPED:
        card = json.loads((path.parent / "card.json").read_text())
        logged = read_episode_log(path.parent / "eval_episodes.jsonl")[0]
        steps = min(2, len(logged.actions))
        spec = AgentSpec(
            "checkpoint", path=str(path), collisions=card["evaluation"].get("collisions", "predicted")
        )
        image_size = Config.from_dict(load_checkpoint(path)["config"]).model.image_size
        again = run_episode(
            spec, logged.task, logged.seed, steps, card["evaluation"]["multi_language"], image_size
        )
        assert again.error is None and again.instruction == logged.instruction, again.error
        assert again.codes[:steps] == logged.codes[:steps], path
        for now, then in zip(again.actions[:steps], logged.actions[:steps]):
            assert now["gripper_open"] == then["gripper_open"], path
            assert max(abs(a - b) for a, b in zip(now["position"], then["position"])) < 1e-4, path
