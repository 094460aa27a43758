"""The Viser viewer's live server: its page, each view's page, the refusals."""

import urllib.request

import pytest

from backend.service.viewer import Viewer
from tests.support.scenes import make_scene


@pytest.fixture(scope="module")
def viewer():
    viewer = Viewer(port=0)
    viewer.start()
    yield viewer
    viewer.stop()


# In process: the page is served and bad calls are refused. What show() and the slider draw (the
# step described, the poses shown) is checked where a user sees it, in chromium
# (tests/e2e/test_viewer_browser.py).
def test_viewer_serves_its_page(viewer):
    assert viewer.url.startswith("http://127.0.0.1:") and not viewer.url.endswith(":0")
    with urllib.request.urlopen(viewer.url + "/", timeout=10) as response:
        assert response.status == 200
        assert b"<html" in response.read(2000).lower()


def test_show_refuses_a_step_outside_the_episode_and_an_empty_episode(viewer):
    scenes = [make_scene(30, seed=i) for i in range(3)]
    for t in (3, -1):
        with pytest.raises(ValueError, match="outside the episode's steps 0..2"):
            viewer.show("episode 1", scenes, t=t)
    with pytest.raises(ValueError, match="at least one step"):
        viewer.show("empty", [])
    viewer.show("episode 1", scenes, t=2)  # refusals leave it working


def test_each_view_has_its_own_page_and_bad_view_ids_are_refused(viewer):
    assert viewer.url_for() == viewer.url  # the default view: the plain page
    page = viewer.url_for("tab-1")
    assert page == f"{viewer.url}/?websocket={viewer.url.replace('http://', 'ws://')}/view/tab-1"
    for bad in ("", "a/b", "x" * 65, "tab 1"):
        with pytest.raises(ValueError, match="view id"):
            viewer.url_for(bad)
        with pytest.raises(ValueError, match="view id"):
            viewer.show("episode", [make_scene(3)], view=bad)
