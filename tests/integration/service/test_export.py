"""An episode exported whole: JSON with every step and frame, HDF5 with the arrays a script reads."""

from __future__ import annotations

import base64
import io
import json

import numpy as np
import pytest
from fastapi.testclient import TestClient

from backend.service.app import create_app
from backend.service.codec import png_bytes
from backend.service.settings import Settings
from db import Store
from sim.cameras import CAMERA_NAMES


@pytest.fixture(scope="module")
def logged(tmp_path_factory):
    db_url = f"sqlite:///{tmp_path_factory.mktemp('export') / 'experact.db'}"
    store = Store(db_url)
    steps = [
        {
            "t": t,
            "skill_code": [3, 7][t],
            "forced": t == 1,
            "action": {
                "position": [0.1 * t, 0.0, 0.9],
                "quaternion": [0.0, 0.0, 0.0, 1.0],
                "gripper_open": t == 0,
                "ignore_collisions": True,
            },
            "trace": {
                "code": [3, 7][t],
                "translation_top": [{"position": [0.1 * t, 0.0, 0.9], "probability": 0.5}],
            },
            "phase": ["approach", None][t],
            "nearest": "drawer",
        }
        for t in range(2)
    ]
    episode = store.record_episode(
        "open_drawer", "open the top drawer", "live", steps, True, None, 3.5, variation=2, seed=7
    )
    images = {
        t: {camera: np.full((8, 8, 3), 10 * t + c, dtype=np.uint8) for c, camera in enumerate(CAMERA_NAMES)}
        for t in range(3)
    }
    for t, by_camera in images.items():
        store.add_frames(episode, t, {camera: png_bytes(image) for camera, image in by_camera.items()})
    store.close()
    app = create_app(Settings(db_url=db_url, untrained_config="tiny", viewer=False, workers=1))
    with TestClient(app) as client:
        yield client, episode, steps, images


def test_the_json_export_holds_the_record_every_step_and_every_frame(logged):
    client, episode, steps, images = logged
    response = client.get(f"/episodes/{episode}/export")
    assert (
        response.status_code == 200 and f"episode-{episode}.json" in response.headers["content-disposition"]
    )
    body = response.json()
    assert body["format"] == "experact-episode/1" and body["episode"]["instruction"] == "open the top drawer"
    assert (
        body["episode"]["variation_instruction"] == "open the top drawer"
        and body["episode"]["success"] is True
    )
    assert [s["skill_code"] for s in body["steps"]] == [3, 7] and body["steps"][1]["forced"] is True
    assert body["steps"][0]["trace"]["translation_top"][0]["probability"] == 0.5
    from PIL import Image

    front = Image.open(io.BytesIO(base64.b64decode(body["frames"]["2"]["front"])))
    assert np.array_equal(np.asarray(front), images[2]["front"]) and set(body["frames"]) == {"0", "1", "2"}


def test_the_hdf5_export_reads_as_arrays(logged):
    import h5py

    client, episode, steps, images = logged
    response = client.get(f"/episodes/{episode}/export?format=hdf5")
    assert response.status_code == 200 and response.headers["content-type"] == "application/x-hdf5"
    with h5py.File(io.BytesIO(response.content), "r") as f:
        assert json.loads(f.attrs["episode"])["seed"] == 7
        wrist = f["observations/images/wrist"][()]
        assert wrist.shape == (3, 8, 8, 3) and np.array_equal(wrist[1], images[1]["wrist"])
        np.testing.assert_allclose(f["action/position"][()], [[0.0, 0.0, 0.9], [0.1, 0.0, 0.9]], atol=1e-6)
        assert f["action/gripper_open"][()].tolist() == [True, False]
        assert f["skill/code"][()].tolist() == [3, 7] and f["skill/forced"][()].tolist() == [False, True]
        assert [p.decode() for p in f["step/phase"][()]] == ["approach", ""]
        assert json.loads(f["step/trace"][0])["code"] == 3


def test_exporting_an_episode_that_is_not_there_is_a_404(logged):
    client = logged[0]
    assert client.get("/episodes/999999/export").status_code == 404
    assert client.get("/episodes/999999/export?format=hdf5").status_code == 404
    assert client.get("/episodes/1/export?format=csv").status_code == 422
