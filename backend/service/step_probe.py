"""Probing one step of a logged episode: "what if skill k" and word attribution at step t.

The observation of step t is not stored (only its camera PNGs are), but the simulator is
deterministic: reset the episode's task to its seed and variation, replay the logged actions
0..t-1 while the agent takes in each observation (so its history is the one it had), and
probe at step t. The replayed front camera is compared with the logged one, so the answer
says whether the replay really reached the logged state.
"""

from __future__ import annotations

import io

import numpy as np
from PIL import Image

from backend.evaluation.attribution import attribute
from model.agent import Agent
from sim.actions import Action
from sim.env import TaskEnv
from sim.observation import Observation

COMPARE_CAMERA = "front"


class ReplayError(ValueError):
    """The episode cannot be replayed to that step (no seed, no such step, a failed action)."""


def replay_to(env: TaskEnv, agent: Agent, episode: dict, t: int) -> Observation:
    """Reset `env` to the episode's layout and replay its first `t` actions; the agent's
    history ends up as it was when it acted at step t."""
    steps = episode.get("steps_detail") or []
    if episode.get("seed") is None:
        raise ReplayError(f"episode {episode['id']} has no seed: it cannot be replayed")
    if not 0 <= t < len(steps):
        raise ReplayError(f"episode {episode['id']} has steps 0..{len(steps) - 1}, not step {t}")
    observation = env.reset(int(episode["seed"]), episode.get("variation"))
    agent.reset()
    for step in steps[:t]:
        agent.advance(observation, step["skill_code"])
        result = env.step(Action.from_dict(step["action"]))
        if result.failure is not None:  # the logged episode went on, so the replay has diverged
            raise ReplayError(
                f"replaying step {step['t']} of episode {episode['id']} failed "
                f"({result.failure.value}): the replay does not reach step {t}"
            )
        observation = result.observation
    return observation


def frame_difference(observation: Observation, logged_png: bytes | None) -> float | None:
    """Mean absolute difference (0..255) between the replayed and the logged camera image."""
    if logged_png is None:
        return None
    logged = np.asarray(Image.open(io.BytesIO(logged_png)).convert("RGB"), dtype=np.int16)
    replayed = observation.cameras[COMPARE_CAMERA].rgb.astype(np.int16)
    if logged.shape != replayed.shape:
        return None
    return float(np.abs(logged - replayed).mean())


def replay_check(observation: Observation, logged_png: bytes | None) -> dict:
    """How the replayed camera image compares with the logged one (0 and True: identical)."""
    difference = frame_difference(observation, logged_png)
    return {
        "camera": COMPARE_CAMERA,
        "mean_abs_difference": difference,
        "matches_log": None if difference is None else difference == 0.0,
    }


def predict_request(
    agent: Agent, episode: dict, t: int, logged_png: bytes | None, image_size: int
) -> tuple[dict, dict]:
    """The body of a POST /predict for step `t` of a logged episode (its instruction and the
    replayed observation, depth as float32: lossless, so /predict sees what the agent saw), and the
    replay's check against the log."""
    from backend.service.codec import encode_observation  # the wire format is the service's

    with TaskEnv(episode["task"], image_size=image_size) as env:
        observation = replay_to(env, agent, episode, t)
    return {
        "instruction": episode["instruction"],
        "observation": encode_observation(observation, "float32"),
    }, replay_check(observation, logged_png)


MOVES_M = 0.05  # an intervention that moves the action farther than this changes what the agent does
TURNS_DEG = 15.0  # ...or turns it more than this
BARELY_M, BARELY_DEG = 0.02, 5.0  # ...and one under both, for every code or word, barely matters


def probe_step(agent: Agent, episode: dict, t: int, logged_png: bytes | None, image_size: int) -> dict:
    """Replay `episode` to step `t`, then force every code in turn and vary every word there; each
    answer says where its action ends (the nearest part of the scene) and how it moved, and each
    kind of probe gets a one-line reading."""
    with TaskEnv(episode["task"], image_size=image_size) as env:
        observation = replay_to(env, agent, episode, t)
        step = episode["steps_detail"][t]
        what_if = agent.what_if(observation, episode["instruction"]) if agent.codebook_size else None
        words = attribute(agent, observation, episode["instruction"])
        own = (what_if or {}).get("own", {}).get("action") or words["action"]
        where = {
            "nearest": env.nearest_part(own["position"])[0],
            "nearest_before": env.nearest_part(observation.gripper_pose[:3])[0],
        }
        for answer in [*((what_if or {}).get("codes") or []), *words["variants"]]:
            answer.update(explain(env, own, where["nearest"], answer["action"]))
    if what_if:
        what_if["own"].update(where)
        what_if["reading"] = reading(
            what_if["codes"],
            "code",
            "the skill code",
            plural=False,
            label=lambda row: f"forcing code {row['code']}",
        )
    words.update(where)
    words["reading"] = reading(
        words["variants"],
        "change of word",
        "the words",
        label=lambda row: f"{row['change']} ({row['word']!r})",
    )
    return {
        "episode_id": episode["id"],
        "t": t,
        "instruction": episode["instruction"],
        "logged": {"skill_code": step["skill_code"], "forced": step["forced"], "action": step["action"]},
        "replay": replay_check(observation, logged_png),
        "what_if": what_if,
        "words": words,
    }


def explain(env: TaskEnv, own: dict, own_nearest: str, other: dict) -> dict:
    """Where `other` (an action's dict) ends, and its move from the agent's own action (`own`, which
    ends nearest `own_nearest`) in words."""
    nearest, _ = env.nearest_part(other["position"])
    delta = np.subtract(other["position"], own["position"])
    parts = []
    if abs(delta[2]) >= 0.01:
        parts.append(f"{abs(delta[2]) * 100:.0f} cm {'up' if delta[2] > 0 else 'down'}")
    if np.linalg.norm(delta[:2]) >= 0.01:
        parts.append(f"{np.linalg.norm(delta[:2]) * 100:.0f} cm across")
    if nearest != own_nearest:
        parts.append(f"toward {nearest}")
    return {"nearest": nearest, "move": ", ".join(parts) or "in place"}


def _change(row: dict) -> str:
    """How far one intervention moved the action, in the table's own numbers."""
    parts = [f"{row['translation_m'] * 100:.1f} cm", f"{row['rotation_deg']:.0f} degrees"]
    return ", ".join(parts) + (", and the gripper flips" if row["gripper_flip"] else "")


def reading(rows: list[dict], unit: str, what: str, plural: bool = True, label=lambda row: "one") -> str:
    """One line on what the probe found, from the same numbers as its table: how many of the
    interventions change the action (move it over MOVES_M, turn it over TURNS_DEG or flip the
    gripper), and which changes it most and by how much (`label(row)` names an intervention)."""
    verb = {"decide": "decide", "matter": "matter"} if plural else {"decide": "decides", "matter": "matters"}
    if not rows:
        return f"no {unit} to try here"
    biggest = max(
        rows,
        key=lambda r: (r["gripper_flip"], max(r["translation_m"] / MOVES_M, r["rotation_deg"] / TURNS_DEG)),
    )
    most = f"{label(biggest)} changes it most: {_change(biggest)}"
    changed = [
        r for r in rows if r["translation_m"] > MOVES_M or r["rotation_deg"] > TURNS_DEG or r["gripper_flip"]
    ]
    if not changed:
        barely = all(r["translation_m"] < BARELY_M and r["rotation_deg"] < BARELY_DEG for r in rows)
        return (
            f"{what} {'barely ' + verb['matter'] if barely else verb['matter'] + ' little'} here: no {unit} moves "
            f"the action {MOVES_M * 100:.0f} cm or turns it {TURNS_DEG:.0f} degrees; {most}"
        )
    toward = sorted({r["nearest"] for r in changed})
    return (
        f"{what} {verb['decide']} here: {len(changed)} of {len(rows)} ({unit}) move the action over "
        f"{MOVES_M * 100:.0f} cm, turn it over {TURNS_DEG:.0f} degrees or flip the gripper, toward "
        f"{', '.join(toward[:4])}{', ...' if len(toward) > 4 else ''}; {most}"
    )
