"""Property-based hostile bodies for /predict and /episodes (hypothesis): whatever arrives, the
answer is never a 5xx, and every row in the log belongs to a request that was answered 2xx."""

from __future__ import annotations

import copy
import json

import pytest
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from backend.service.app import create_app
from backend.service.codec import encode_observation
from backend.service.settings import Settings
from db import Store
from sim.env import TaskEnv

# Text with everything a client might send: lone surrogates, NUL and other controls, bidi and
# zero-width characters, look-alikes.
TEXT = st.text(st.characters(exclude_categories=[]), max_size=40) | st.sampled_from(
    ["open the \ud800 drawer", "open\x00 the drawer", "\u202eopen the drawer", "d\u0433\u0430wer", ""]
)
SCALARS = (
    st.none()
    | st.booleans()
    | st.integers(min_value=-(2**70), max_value=2**70)
    | st.floats(allow_nan=True, allow_infinity=True)
    | TEXT
)
JSONISH = st.recursive(
    SCALARS,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(TEXT, inner, max_size=4),
    max_leaves=12,
)


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    db_url = f"sqlite:///{tmp_path_factory.mktemp('fuzz') / 'experact.db'}"
    app = create_app(Settings(db_url=db_url, untrained_config="tiny", viewer=False, workers=1, max_queue=2))
    with TaskEnv("open_drawer", image_size=64) as env:
        body = {"instruction": "open the top drawer", "observation": encode_observation(env.reset(seed=5))}
    with TestClient(app, raise_server_exceptions=False) as client:
        yield client, db_url, body, {"predict": 0, "episodes": 0}


def _mutate(body: dict, path: list, value):
    """`body` with the value at `path` (keys or indices, as far as they reach) replaced."""
    changed, node = copy.deepcopy(body), None
    node = changed
    for key in path[:-1]:
        if isinstance(node, dict) and key in node:
            node = node[key]
        elif isinstance(node, list) and isinstance(key, int) and 0 <= key < len(node):
            node = node[key]
        else:
            break
    last = path[-1] if path else "instruction"
    if isinstance(node, dict):
        node[last if isinstance(last, str) else "instruction"] = value
    elif isinstance(node, list) and node:
        node[int(last) % len(node) if isinstance(last, int) else 0] = value
    return changed


FIELDS = st.sampled_from(
    [
        ["instruction"],
        ["force_code"],
        ["agent"],
        ["observation", "gripper_pose"],
        ["observation", "gripper_pose", 0],
        ["observation", "gripper_open"],
        ["observation", "finger_positions"],
        ["observation", "timestep"],
        ["observation", "cameras"],
        ["observation", "cameras", "front", "rgb_png"],
        ["observation", "cameras", "front", "depth", "encoding"],
        ["observation", "cameras", "front", "depth", "data"],
        ["observation", "cameras", "wrist", "intrinsics", 0],
        ["observation", "cameras", "left_shoulder", "extrinsics"],
        ["observation", "extra"],
        ["extra"],
    ]
)


def _post(client, path: str, payload) -> int:
    try:
        text = json.dumps(payload, allow_nan=True)
    except (UnicodeEncodeError, ValueError):
        return 0
    response = client.post(
        path, content=text.encode("utf-8", "surrogatepass"), headers={"content-type": "application/json"}
    )
    assert response.status_code < 500, (path, response.status_code, response.text[:300])
    return response.status_code


@settings(
    max_examples=120,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(field=FIELDS, value=JSONISH)
def test_predict_never_answers_5xx_to_a_hostile_body(served, field, value):
    client, _, body, answered = served
    if _post(client, "/predict", _mutate(body, field, value)) == 200:
        answered["predict"] += 1


@settings(
    max_examples=100,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(
    body=st.dictionaries(
        st.sampled_from(
            ["instruction", "task", "variation", "seed", "force_code", "max_steps", "agent", "extra"]
        ),
        JSONISH,
        max_size=5,
    )
)
def test_episodes_never_answers_5xx_to_a_hostile_body(served, body):
    client, _, _, answered = served
    if _post(client, "/episodes", body) == 202:
        answered["episodes"] += 1


def test_every_logged_row_was_answered_2xx(served):
    client, db_url, _, answered = served
    store = Store(db_url)
    try:
        assert store.count_predictions() == answered["predict"]
        assert store.count_episodes(source="live") == answered["episodes"]
    finally:
        store.close()
    assert client.get("/health").status_code == 200
