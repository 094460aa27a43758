"""The Viser viewer in a real browser: the page loads, WebGL draws the voxels, the slider scrubs
the steps and the panel describes the step shown."""

import io
import os
import re
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace

import numpy as np
import pytest
from PIL import Image

from backend.service.step_scene import StepScene
from backend.service.viewer import Viewer

pytestmark = [
    pytest.mark.skipif(
        not os.path.exists("/usr/bin/chromium"),
        reason="/usr/bin/chromium is missing: the browser tests need Debian's chromium",
    ),
]

EDGE = 0.01


def block_on_slab() -> StepScene:
    """A red 15^3 block on a 40 x 40 blue slab: ~5,000 voxels, colours easy to find in pixels."""
    slab = np.stack(np.meshgrid(np.arange(40), np.arange(40), [0], indexing="ij"), -1).reshape(-1, 3)
    block = np.stack(
        np.meshgrid(np.arange(12, 27), np.arange(12, 27), np.arange(1, 16), indexing="ij"), -1
    ).reshape(-1, 3)
    index = np.concatenate([slab, block])  # (N, 3)
    colors = np.concatenate([np.tile([40, 60, 220], (len(slab), 1)), np.tile([230, 30, 30], (len(block), 1))])
    centers = np.array([0.0, -0.2, 0.75]) + (index + 0.5) * EDGE
    return StepScene(
        voxel_centers=centers,
        voxel_colors=colors,
        voxel_edge=EDGE,
        top_positions=centers[-3:],
        top_probabilities=np.float32([0.6, 0.3, 0.1]),
        predicted_position=centers[-1] + [0, 0, 0.05],
        predicted_quaternion=[1.0, 0.0, 0.0, 0.0],
        predicted_gripper_open=True,
        expert_position=centers[-1] + [0.03, 0, 0.05],
        expert_quaternion=[1.0, 0.0, 0.0, 0.0],
        skill_code=3,
        title="pick up the red block",
    )


def red_share(pixels: np.ndarray) -> float:
    r, g, b = (pixels[..., i].astype(int) for i in range(3))
    return float(np.mean((r > g + 60) & (r > b + 60)))


def green_share(pixels: np.ndarray) -> float:
    """The expert's glyph (and every pose frame's y axis) is green."""
    r, g, b = (pixels[..., i].astype(int) for i in range(3))
    return float(np.mean((g > r + 60) & (g > b + 60)))


def canvas_pixels(page) -> np.ndarray:
    png = page.screenshot(clip=page.locator("canvas").first.bounding_box(), timeout=10_000)
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))  # (H, W, 3)


def wait_until(condition, timeout: float = 20.0, every: float = 0.25):
    """Poll `condition()` until it is true (returned) or the time is up (its last value returned)."""
    deadline = time.monotonic() + timeout
    while not (value := condition()) and time.monotonic() < deadline:
        time.sleep(every)
    return value


def three_steps() -> list[StepScene]:
    """Steps 0 and 2 with the expert's pose 12 cm beside the predicted one, step 1 without it."""
    base = block_on_slab()
    expert = replace(base, expert_position=base.predicted_position + [0.0, 0.12, 0.03])
    without = replace(base, expert_position=None, expert_quaternion=None)
    return [
        replace(expert, skill_code=3, title="reach"),
        replace(without, skill_code=5, title="grasp"),
        replace(expert, skill_code=7, title="lift"),
    ]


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


def shown_step(page) -> tuple[int, int, int]:
    """(the slider's value, its maximum, the step the panel describes), as the page shows them."""
    slider = page.locator(
        "[role=slider]"
    ).first  # the step slider's thumb; get_by_role would skip a disabled one
    described = re.search(r"step (\d+) of \d+ \(0\.\.\d+\)", page.inner_text("body"))
    return (
        int(slider.get_attribute("aria-valuenow")),
        int(slider.get_attribute("aria-valuemax")),
        int(described.group(1)) if described else -1,
    )


def test_the_slider_scrubs_the_steps_and_the_panel_describes_the_one_shown(browser, viewer):
    viewer.show("scrub test", three_steps(), t=2)
    page = browser.new_page(viewport={"width": 1024, "height": 768})
    try:
        page.goto(viewer.url, timeout=20_000)
        page.wait_for_selector("text=step 2 of 3 (0..2)", timeout=20_000)
        assert shown_step(page) == (2, 2, 2)
        panel = page.inner_text("body")
        assert (
            "scrub test" in panel
            and "skill code: 7" in panel
            and "lift" in panel
            and "expert pose: green" in panel
        )
        with_expert = wait_until(lambda: green_share(canvas_pixels(page)))  # the scene arrives after the page
        assert with_expert > 0, "no pose is drawn"

        slider = page.locator("[role=slider]").first
        assert slider.get_attribute("aria-disabled") == "false"
        slider.focus()
        page.keyboard.press("ArrowLeft")  # as a user scrubs: the server draws step 1
        page.wait_for_selector("text=step 1 of 3 (0..2)", timeout=10_000)
        assert shown_step(page) == (1, 2, 1)
        panel = page.inner_text("body")
        assert "skill code: 5" in panel and "grasp" in panel and "expert pose" not in panel
        # step 1 has no expert pose: its green glyph and frame are hidden, the predicted frame's axis stays
        assert wait_until(lambda: green_share(canvas_pixels(page)) < 0.7 * with_expert), (
            "the expert pose stayed"
        )

        for _ in range(3):
            page.keyboard.press("ArrowRight")
        page.wait_for_selector("text=step 2 of 3 (0..2)", timeout=10_000)
        assert wait_until(
            lambda: shown_step(page) == (2, 2, 2), timeout=5
        )  # the last step is as far as it goes

        # show() from the server side: an open page follows it, and a one-step episode has nothing to scrub
        viewer.show("another episode", three_steps()[:1], t=0)
        page.wait_for_selector("text=step 0 of 1 (0..0)", timeout=10_000)
        assert "another episode" in page.inner_text("body") and shown_step(page) == (0, 0, 0)
        assert slider.get_attribute("aria-disabled") == "true"
    finally:
        page.close()


def test_shows_from_several_threads_leave_the_slider_on_the_step_described(browser, viewer):
    steps = three_steps() + [replace(block_on_slab(), title="release")]

    def worker(t):
        for _ in range(5):
            viewer.show(f"thread {t}", steps, t=t)

    with ThreadPoolExecutor(4) as pool:
        list(pool.map(worker, range(4)))  # re-raises here any worker's exception
    viewer.show("after the threads", steps, t=1)  # still working after them
    page = browser.new_page(viewport={"width": 1024, "height": 768})
    try:
        page.goto(viewer.url, timeout=20_000)
        page.wait_for_selector("text=step 1 of 4 (0..3)", timeout=20_000)
        assert shown_step(page) == (1, 3, 1) and "after the threads" in page.inner_text("body")
        with ThreadPoolExecutor(4) as pool:  # and with a page open, the last show wins on it too
            list(pool.map(worker, range(4)))
        viewer.show("settled", steps, t=3)
        page.wait_for_selector("text=settled", timeout=10_000)
        assert wait_until(lambda: shown_step(page) == (3, 3, 3), timeout=10), shown_step(page)
    finally:
        page.close()


def test_a_30000_voxel_episode_is_drawn_and_scrubbed(browser, viewer):
    rng = np.random.default_rng(0)

    def big(n, code):
        centers = rng.uniform((0.0, -0.3, 0.75), (0.6, 0.3, 1.1), (n, 3))
        return replace(
            block_on_slab(),
            voxel_centers=centers,
            voxel_colors=rng.integers(0, 256, (n, 3), dtype=np.uint8),
            skill_code=code,
        )

    viewer.show("big", [big(30_000, 1), big(20_000, 2)], t=0)
    page = browser.new_page(viewport={"width": 1024, "height": 768})
    try:
        page.goto(viewer.url, timeout=20_000)
        page.wait_for_selector("text=step 0 of 2 (0..1)", timeout=20_000)
        page.locator("[role=slider]").first.focus()
        page.keyboard.press("ArrowRight")
        page.wait_for_selector("text=step 1 of 2 (0..1)", timeout=20_000)
        assert "skill code: 2" in page.inner_text("body")  # written once the server has drawn the step
    finally:
        page.close()


def test_two_tabs_keep_their_own_views(browser, viewer):
    """Each tab opens its own view: a show() into one view, or scrubbing in one tab, leaves the other."""
    viewer.show("episode A", three_steps(), t=0, view="tab-a")
    viewer.show("episode B", three_steps()[:2], t=1, view="tab-b")
    a = browser.new_page(viewport={"width": 900, "height": 700})
    b = browser.new_page(viewport={"width": 900, "height": 700})
    try:
        a.goto(viewer.url_for("tab-a"), timeout=20_000)
        b.goto(viewer.url_for("tab-b"), timeout=20_000)
        a.wait_for_selector("text=episode A", timeout=20_000)
        b.wait_for_selector("text=episode B", timeout=20_000)
        assert shown_step(a) == (0, 2, 0) and shown_step(b) == (1, 1, 1)
        assert "episode B" not in a.inner_text("body") and "episode A" not in b.inner_text("body")

        a.bring_to_front()  # a background tab gets no animation frames, and the waits below poll on them
        a.locator("[role=slider]").first.focus()
        a.keyboard.press("ArrowRight")  # scrubbing in one tab
        a.wait_for_selector("text=step 1 of 3 (0..2)", timeout=10_000)
        viewer.show("episode C", three_steps(), t=2, view="tab-a")  # and a new episode in its view
        a.wait_for_selector("text=episode C", timeout=10_000)
        assert wait_until(lambda: shown_step(a) == (2, 2, 2), timeout=5)
        b.bring_to_front()
        assert shown_step(b) == (1, 1, 1) and "episode B" in b.inner_text("body")
        # A marker sent to b's view after C: a wrongly shared C would have reached b before it.
        viewer.show("episode D", three_steps()[:2], t=1, view="tab-b")
        b.wait_for_selector("text=episode D", timeout=10_000)
        assert "episode C" not in b.inner_text("body") and "episode C" in a.inner_text("body")
    finally:
        a.close()
        b.close()


def test_the_panel_sets_top_k_and_voxel_opacity_and_shows_a_colour_bar(browser, viewer):
    viewer.show("controls", [block_on_slab()], t=0, view="controls")
    page = browser.new_page(viewport={"width": 1024, "height": 768})
    try:
        page.goto(viewer.url_for("controls"), timeout=20_000)
        page.wait_for_selector("text=heatmap probability, top 3 voxels", timeout=20_000)
        body = page.inner_text("body")
        assert "p 0.100" in body and "p 0.600" in body  # the colour bar's ends: the 3rd and the best voxel
        red = wait_until(lambda: red_share(canvas_pixels(page)))
        assert red > 0.005, "the red block is not drawn"

        top_k = page.locator("[role=slider]").nth(1)  # step, heatmap top-k, voxel opacity
        top_k.focus()
        page.keyboard.press("Home")
        page.wait_for_selector("text=heatmap probability, top 1 voxel", timeout=10_000)
        body = page.inner_text("body")
        assert "p 0.600" in body and "p 0.100" not in body  # the colour bar now ends at the best voxel alone

        opacity = page.locator("[role=slider]").nth(2)
        opacity.focus()
        page.keyboard.press("Home")  # opacity 0: the voxels are hidden
        assert wait_until(lambda: red_share(canvas_pixels(page)) < 0.2 * red), "the voxels did not hide"
        page.keyboard.press("End")  # opaque again
        assert wait_until(lambda: red_share(canvas_pixels(page)) > 0.8 * red), "the voxels did not come back"
    finally:
        page.close()
