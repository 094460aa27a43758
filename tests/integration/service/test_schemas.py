"""Hostile input through the real app: every refusal is a 4xx with a sentence, nothing is
logged for it, and the server stays up (issue: 500s on hostile input)."""

from __future__ import annotations

import base64
import copy
import io
import json
import struct
import zlib

import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image

from backend.service.app import create_app
from backend.service.codec import encode_observation
from backend.service.settings import Settings
from db import Store
from sim.env import TaskEnv

MAX_BODY = 2 * 1024 * 1024


@pytest.fixture(scope="module")
def db_url(tmp_path_factory):
    return f"sqlite:///{tmp_path_factory.mktemp('hostile') / 'experact.db'}"


@pytest.fixture(scope="module")
def client(db_url):
    app = create_app(
        Settings(db_url=db_url, untrained_config="tiny", viewer=False, workers=1, max_body_bytes=MAX_BODY)
    )
    with TestClient(app, raise_server_exceptions=False) as client:
        yield client


@pytest.fixture(scope="module")
def body():
    with TaskEnv("open_drawer", image_size=64) as env:
        observation = env.reset(seed=5)
    return {"instruction": "open the top drawer", "observation": encode_observation(observation)}


def logged(db_url) -> int:
    store = Store(db_url)
    try:
        return store.count_predictions()
    finally:
        store.close()


def post_raw(client, path: str, text: str):
    return client.post(path, content=text.encode(), headers={"content-type": "application/json"})


def refused(response, status=422, *fragments):
    assert response.status_code == status, response.text
    detail = json.dumps(response.json()["detail"])
    for fragment in fragments:
        assert fragment in detail, detail
    return detail


def png_header_only(width: int, height: int) -> bytes:
    """A PNG that claims width x height (RGB) with one tiny IDAT: what a decompression bomb looks
    like before anyone decodes it."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(b"\0" * 64))
        + chunk(b"IEND", b"")
    )


def with_camera(body, **changes):
    changed = copy.deepcopy(body)
    changed["observation"]["cameras"]["front"].update(changes)
    return changed


def test_a_decompression_bomb_and_oversized_images_are_refused_from_their_header(client, body, db_url):
    bomb = base64.b64encode(png_header_only(20000, 20000)).decode()
    refused(client.post("/predict", json=with_camera(body, rgb_png=bomb)), 422, "front.rgb_png")
    buffer = io.BytesIO()
    Image.new("RGB", (1024, 1024)).save(buffer, format="PNG")
    big = base64.b64encode(buffer.getvalue()).decode()
    refused(client.post("/predict", json=with_camera(body, rgb_png=big)), 422, "1024 x 1024", "64 x 64")
    assert logged(db_url) == 0
    assert client.get("/health").status_code == 200


def test_nan_and_infinity_literals_get_a_422_that_is_valid_json(client, body, db_url):
    text = json.dumps(body)
    for literal in ("NaN", "Infinity", "-Infinity"):
        bad = text.replace('"timestep": 0', f'"timestep": {literal}').replace(
            '"gripper_open": 1.0', f'"gripper_open": {literal}'
        )
        assert bad != text
        refused(post_raw(client, "/predict", bad), 422, "gripper_open")
        refused(
            post_raw(client, "/episodes", f'{{"instruction": "open the drawer", "seed": {literal}}}'),
            422,
            "seed",
        )
    extrinsics = copy.deepcopy(body)
    extrinsics["observation"]["cameras"]["front"]["extrinsics"][0][3] = 1e308
    refused(client.post("/predict", json=extrinsics), 422, "front.extrinsics")
    assert logged(db_url) == 0


def test_integers_past_64_bits_are_a_422_on_every_route_that_takes_one(client):
    huge = 10**30
    for path in (
        f"/episodes/{huge}",
        f"/episodes/{huge}/events",
        f"/episodes/1/frames/{huge}/front.png",
        f"/episodes?offset={huge}",
        f"/skills/{huge}/wordcloud.png",
        f"/skills/{huge}/wordcloud.svg",
    ):
        refused(client.get(path), 422)
    refused(client.post(f"/episodes/{huge}/steps/0/probe"), 422)
    refused(client.post("/viewer/show", json={"episode_id": huge}), 422, "episode_id")
    for view in ("", "../x", "a" * 65, "tab 1", "<b>"):  # a view id rides in the viewer's websocket path
        refused(client.post("/viewer/show", json={"episode_id": 1, "view": view}), 422, "view")
    refused(
        client.post("/episodes", json={"instruction": "open the drawer", "variation": huge}), 422, "variation"
    )
    assert client.get(f"/episodes/{2**63 - 1}").status_code == 404  # the largest id is a fine question


def test_observations_that_no_camera_or_gripper_gives_are_refused(client, body, db_url):
    observation = body["observation"]
    front = observation["cameras"]["front"]
    depth = np.frombuffer(base64.b64decode(front["depth"]["data"]), dtype="<f4").copy()
    depth[0] = -0.5
    negative = {"encoding": "float32", "data": base64.b64encode(depth.tobytes()).decode()}
    refused(client.post("/predict", json=with_camera(body, depth=negative)), 422, "negative")
    refused(client.post("/predict", json=with_camera(body, intrinsics=[[0.0] * 3] * 3)), 422, "intrinsics")
    sheared = copy.deepcopy(front["extrinsics"])
    sheared[0][1] += 0.5
    refused(client.post("/predict", json=with_camera(body, extrinsics=sheared)), 422, "rigid")
    for pose in ([0.3, 0.0, 0.5, 0.0, 0.0, 0.0, 0.0], [0.3, 0.0, 0.5, 0.0, 0.0, 0.0, 3.0]):
        bad = copy.deepcopy(body)
        bad["observation"]["gripper_pose"] = pose
        refused(client.post("/predict", json=bad), 422, "quaternion")
    for code in (True, "3", 2.5):
        refused(client.post("/predict", json={**body, "force_code": code}), 422, "force_code")
    assert logged(db_url) == 0
    assert (
        client.post("/predict", json={**body, "force_code": 3}).status_code == 200
    )  # the real thing still works


def test_a_422_neither_echoes_a_long_paste_nor_says_value_error(client):
    paste = "open the drawer " * 400
    detail = refused(client.post("/episodes", json={"instruction": paste}), 422, "characters")
    assert len(detail) < 1000 and "Value error" not in detail


def test_a_chunked_body_over_the_limit_is_a_413(client):
    def chunks():
        for _ in range(40):
            yield b" " * (128 * 1024)

    response = client.post("/predict", content=chunks(), headers={"content-type": "application/json"})
    assert response.status_code == 413 and str(MAX_BODY) in response.json()["detail"]
    assert client.get("/health").status_code == 200


def test_health_shows_no_absolute_paths(client):
    text = json.dumps(client.get("/health").json())
    assert (
        "/work/" not in text and "/home/" not in text and "/usr/" not in text and "site-packages" not in text
    )


def test_the_viewer_stays_on_loopback_when_the_api_binds_every_address(tmp_path):
    # Viser has no authentication: the API's token cannot guard it, so it must not listen off loopback
    app = create_app(
        Settings(
            host="0.0.0.0",
            api_token="secret",
            db_url=f"sqlite:///{tmp_path / 'v.db'}",
            untrained_config="tiny",
            viewer=True,
            viewer_port=0,
            workers=1,
        )
    )
    with TestClient(app) as client:
        assert client.get("/health").json()["viewer_url"].startswith("http://127.0.0.1:")
        assert app.state.services.viewer.host == "127.0.0.1"


@pytest.mark.parametrize(
    "instruction, message",
    [
        ("open the \ud800 drawer", "not valid Unicode"),
        ("open the top\x00 drawer", "control characters (U+0000)"),
        ("open the top\x1b[31m drawer", "control characters (U+001B)"),
    ],
)
def test_text_that_is_not_plain_unicode_is_refused_without_being_repeated(
    client, body, db_url, instruction, message
):
    before = logged(db_url)
    raw = json.dumps({**body, "instruction": instruction})  # \ud800 stays an escape: valid JSON, invalid text
    response = post_raw(client, "/predict", raw)
    assert response.status_code == 422, response.text
    detail = response.json()["detail"]
    assert any(message in error["msg"] for error in detail) and "input" not in json.dumps(detail)
    assert response.headers["x-content-type-options"] == "nosniff"
    assert logged(db_url) == before


def test_format_characters_are_removed_and_a_word_mixing_scripts_is_flagged(client, body, db_url):
    tricky = "open the \u202etop drawer\u202c now, d\u0433\u0430wer\u200d"  # RLO ... PDF, Cyrillic г а, a ZWJ
    response = client.post("/predict", json={**body, "instruction": tricky})
    assert response.status_code == 200, response.text
    warnings = response.json()["warnings"]
    assert len(warnings) == 1 and "CYRILLIC and LATIN" in warnings[0] and "d\u0433\u0430wer" in warnings[0]
    import sqlite3

    with sqlite3.connect(db_url.removeprefix("sqlite:///")) as connection:
        (stored,) = connection.execute(
            "SELECT instruction FROM predictions ORDER BY id DESC LIMIT 1"
        ).fetchone()
    assert stored == "open the top drawer now, d\u0433\u0430wer"  # as typed, in reading order, nothing hidden
    plain = client.post("/predict", json=body)
    assert plain.json()["warnings"] == [] and "content-security-policy" in plain.headers


def test_an_image_is_what_it_claims_to_be_to_its_last_row(client, body, db_url):
    before = logged(db_url)

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    header = struct.pack(">IIBBBBB", 64, 64, 8, 2, 0, 0, 0)  # 64 x 64 RGB: 64 rows of 1 + 192 bytes
    short = (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(b"\0" * (193 * 10)))
        + chunk(b"IEND", b"")
    )
    refused(
        client.post("/predict", json=with_camera(body, rgb_png=base64.b64encode(short).decode())),
        422,
        "front.rgb_png holds image data for 10 of the 64 rows",
    )
    for image in (Image.new("L", (64, 64), 80), Image.new("P", (64, 64)), Image.new("1", (64, 64))):
        buffer = io.BytesIO()
        image.save(buffer, format="PNG")  # 8-bit, palette, 1-bit: not millimetres
        depth = {"encoding": "png16_mm", "data": base64.b64encode(buffer.getvalue()).decode()}
        refused(client.post("/predict", json=with_camera(body, depth=depth)), 422, "16-bit single-channel")
    far = copy.deepcopy(body)
    far["observation"]["gripper_pose"][0] = 1e300
    refused(client.post("/predict", json=far), 422, "within the scene bounds plus 0.5 m")
    fingers = copy.deepcopy(body)
    fingers["observation"]["finger_positions"] = [1e9, -5.0]
    refused(client.post("/predict", json=fingers), 422, "finger_positions", "0 (closed) to 0.04")
    garbage = base64.b64encode(b"\x89PNG\r\n\x1a\nnot really").decode()
    detail = refused(client.post("/predict", json=with_camera(body, rgb_png=garbage)), 422, "front.rgb_png")
    assert " at 0x" not in detail  # no Python object addresses
    assert logged(db_url) == before
