"""The Viser viewer in a real browser: the page loads, WebGL draws the voxels."""

import io
import os
import time

import numpy as np
import pytest
from PIL import Image

from backend.viewer import StepScene, Viewer

pytestmark = pytest.mark.skipif(not os.path.exists("/usr/bin/chromium"),
                                reason="/usr/bin/chromium is missing: the browser tests need Debian's chromium")

EDGE = 0.01


def block_on_slab() -> StepScene:
    """A red 15^3 block on a 40 x 40 blue slab: ~5,000 voxels, colours easy to find in pixels."""
    slab = np.stack(np.meshgrid(np.arange(40), np.arange(40), [0], indexing="ij"), -1).reshape(-1, 3)
    block = np.stack(np.meshgrid(np.arange(12, 27), np.arange(12, 27), np.arange(1, 16), indexing="ij"),
                     -1).reshape(-1, 3)
    index = np.concatenate([slab, block])  # (N, 3)
    colors = np.concatenate([np.tile([40, 60, 220], (len(slab), 1)), np.tile([230, 30, 30], (len(block), 1))])
    centers = np.array([0.0, -0.2, 0.75]) + (index + 0.5) * EDGE
    return StepScene(
        voxel_centers=centers, voxel_colors=colors, voxel_edge=EDGE,
        top_positions=centers[-3:], top_probabilities=np.float32([0.6, 0.3, 0.1]),
        predicted_position=centers[-1] + [0, 0, 0.05], predicted_quaternion=[1.0, 0.0, 0.0, 0.0],
        predicted_gripper_open=True, expert_position=centers[-1] + [0.03, 0, 0.05],
        expert_quaternion=[1.0, 0.0, 0.0, 0.0], skill_code=3, title="pick up the red block")


def red_share(pixels: np.ndarray) -> float:
    r, g, b = (pixels[..., i].astype(int) for i in range(3))
    return float(np.mean((r > g + 60) & (r > b + 60)))


@pytest.fixture
def viewer():
    viewer = Viewer(port=0)
    viewer.start()
    yield viewer
    viewer.stop()


def test_viewer_renders_voxels_in_chromium(browser, viewer, artifacts_dir):
    viewer.show("browser test", [block_on_slab()], t=0)
    page = browser.new_page(viewport={"width": 1024, "height": 768})
    try:
        page.goto(viewer.url, timeout=20_000)
        canvas = page.locator("canvas").first
        canvas.wait_for(state="visible", timeout=20_000)
        # The scene arrives over the websocket after the page loads: poll until the block shows.
        # A page screenshot clipped to the canvas: an element screenshot waits for the canvas to
        # be "stable", which a continuously rendering WebGL canvas may never be.
        deadline = time.monotonic() + 20
        while True:
            png = page.screenshot(clip=canvas.bounding_box(), timeout=10_000)
            pixels = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))  # (H, W, 3)
            if red_share(pixels) > 0.005 or time.monotonic() > deadline:
                break
            time.sleep(0.5)
        with open(os.path.join(artifacts_dir, "viewer.png"), "wb") as f:
            f.write(png)
    finally:
        page.close()
    assert pixels.std() > 10, "the canvas is blank"
    assert len(np.unique(pixels.reshape(-1, 3) // 32, axis=0)) > 5, "the canvas has only one colour region"
    assert red_share(pixels) > 0.005, "the red voxels are not visible on the canvas"
