"""The dashboard's pages in a real browser against the real server (`experact serve --untrained tiny`).

One server for the module; the tests run in file order and share its database: the Live test
runs an episode, the Skills and Episodes pages then show what it logged.
"""

import os
import time

import pytest
from playwright.sync_api import expect

from tests.support.serving import api, api_bytes, running_server

pytestmark = [
    pytest.mark.skipif(
        not os.path.exists("/usr/bin/chromium"),
        reason="/usr/bin/chromium is missing: the browser tests need Debian's chromium",
    ),
]

EPISODE_TIMEOUT_S = 120
LIVE_MAX_STEPS = 8  # bounds the run time; the untrained agent usually fails sooner
XSS = "<img src=x onerror=alert(1)>"


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """The real service on free ports with a fresh sqlite file; its log is shown if it dies."""
    with running_server(
        tmp_path_factory.mktemp("e2e-server"), "--untrained", "tiny", "--workers", "2"
    ) as served:
        yield served


@pytest.fixture
def page(browser, server):
    """A fresh page; JavaScript exceptions and dialogs (alert) are recorded on it."""
    context = browser.new_context(viewport={"width": 1280, "height": 1000})
    page = context.new_page()
    page.set_default_timeout(20_000)
    page.js_errors = []
    page.dialogs = []
    page.on("pageerror", lambda exc: page.js_errors.append(str(exc)))

    def on_dialog(dialog):
        page.dialogs.append(dialog.message)
        dialog.dismiss()

    page.on("dialog", on_dialog)
    yield page
    context.close()


def wait_episode(base: str, episode_id: int, timeout: float = EPISODE_TIMEOUT_S) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        episode = api(base, f"/episodes/{episode_id}")
        if episode["status"] in ("finished", "failed"):
            return episode
        assert time.monotonic() < deadline, (
            f"episode {episode_id} still {episode['status']} after {timeout} s"
        )
        time.sleep(0.5)


def finished_episode(server) -> int:
    """The Live test's episode, or (when that test did not run or failed) one made through the API."""
    if "live" not in server["episodes"]:
        answer = api(
            server["base"],
            "/episodes",
            {"instruction": "open the top drawer", "task": "auto", "max_steps": 3},
        )
        wait_episode(server["base"], answer["id"])
        server["episodes"]["live"] = answer["id"]
    return server["episodes"]["live"]


def test_skills_page_empty_state_before_any_episode(page, server):
    page.goto(server["base"] + "/")
    page.wait_for_selector("#empty", state="visible")
    assert page.text_content("#empty").startswith("no skill codes logged yet")
    assert page.locator(".card").count() == 0
    assert not page.js_errors, page.js_errors


def test_live_runs_an_episode_and_streams_its_steps(page, server, artifacts_dir):
    page.goto(server["base"] + "/live")
    expect_banner(page)
    page.fill("#instruction", "open the top drawer")
    page.select_option("#task", "auto")
    page.fill("#max-steps", str(LIVE_MAX_STEPS))
    with page.expect_response(lambda r: r.url.endswith("/episodes") and r.request.method == "POST") as posted:
        page.click("#run")
    assert posted.value.status == 202, posted.value.text()
    episode_id = posted.value.json()["id"]
    server["episodes"]["live"] = episode_id

    page.wait_for_selector("#steps .step", timeout=EPISODE_TIMEOUT_S * 1000)
    page.wait_for_function(
        "() => document.querySelector('#outcome').textContent.trim().length > 0",
        timeout=EPISODE_TIMEOUT_S * 1000,
    )
    outcome = page.text_content("#outcome").strip()
    assert outcome.startswith(("success", "failure")), outcome
    assert page.get_attribute("#outcome", "class").split()[-1] == (
        "success" if outcome == "success" else "failure"
    )

    episode = api(server["base"], f"/episodes/{episode_id}")
    steps = page.locator("#steps .step")
    assert steps.count() == len(episode["steps"]) >= 1  # each streamed step once (replays are not doubled)
    assert page.locator("#timeline .chip").count() == len(episode["steps"])
    first = episode["steps"][0]
    if first["skill_code"] is not None:
        assert page.text_content("#timeline .chip") == str(first["skill_code"])
    # The frames the page shows are the server's images, loaded.
    page.wait_for_function(
        "() => [...document.querySelectorAll('#steps img.frame')].every("
        "i => i.complete && i.naturalWidth > 0)"
    )
    if episode["final_frame_url"]:
        page.wait_for_function(
            "() => { const i = document.querySelector('#final-frame img');"
            " return i && i.complete && i.naturalWidth > 0; }"
        )

    # "What if / words" on the first step: the episode is replayed to it and probed there.
    with page.expect_response(lambda r: r.url.endswith("/steps/0/probe")) as probed:
        page.locator("#steps .step button", has_text="what if / words").first.click()
    assert probed.value.status == 200, probed.value.text()
    page.wait_for_selector("#probe table.probe-codes tbody tr")
    assert page.locator("#probe table.probe-codes tbody tr").count() == 8  # the tiny codebook, each forced
    assert "reproduced the logged camera image exactly" in page.text_content("#probe")
    own = page.locator("#probe table.probe-codes tbody tr.selected .chip").text_content()
    assert own == str(first["skill_code"])  # replayed to step 0, the agent chooses what it logged
    words = page.locator("#probe table.probe-words tbody tr td:first-child").all_text_contents()
    assert {"open", "top", "drawer"} <= set(words)
    body = probed.value.json()  # each probe's one-line reading, and where each answer ends, are on the page
    assert page.locator("#probe p.reading").all_text_contents() == [
        body["what_if"]["reading"],
        body["words"]["reading"],
    ]
    assert page.locator("#probe table.probe-codes tbody tr td:last-child").all_text_contents() == [
        row["nearest"] for row in body["what_if"]["codes"]
    ]
    panel = page.locator("#probe").bounding_box()  # the tables scroll inside their panel, never past it
    for table in page.locator("#probe .table-scroll").all():
        box = table.bounding_box()
        assert box["x"] + box["width"] <= panel["x"] + panel["width"] + 1

    # Re-run with a forced code: same task, variation and seed; both timelines side by side.
    forced = 1
    page.select_option("#rerun-code", str(forced))
    with page.expect_response(lambda r: r.url.endswith("/episodes") and r.request.method == "POST") as posted:
        page.click("#rerun")
    assert posted.value.status == 202, posted.value.text()
    rerun = posted.value.json()
    sent = posted.value.request.post_data_json
    assert sent["force_code"] == forced
    assert (rerun["task"], rerun["variation"], rerun["seed"]) == (
        episode["task"],
        episode["variation"],
        episode["seed"],
    )
    columns = page.locator("#compare .column")
    expect(columns).to_have_count(2)  # drawn once the page has read the POST's answer
    page.wait_for_function(
        """() => {
        const outcome = document.querySelectorAll('#compare .column .outcome')[1];
        return Boolean(outcome) && outcome.textContent.length > 0;
    }""",
        timeout=EPISODE_TIMEOUT_S * 1000,
    )
    assert columns.nth(0).locator(".chip").count() == len(episode["steps"])
    chips = columns.nth(1).locator(".chip").all_text_contents()
    assert chips and set(chips) == {str(forced)}, chips
    assert page.text_content("#outcome").startswith(("success", "failure"))
    assert not page.js_errors, page.js_errors
    page.screenshot(path=os.path.join(artifacts_dir, "live.png"), full_page=True)


def test_skills_page_shows_word_clouds(page, server, artifacts_dir):
    finished_episode(server)
    page.goto(server["base"] + "/")
    expect_banner(page)
    page.wait_for_selector("img.wordcloud")
    page.wait_for_function(
        "() => [...document.querySelectorAll('img.wordcloud')].some(i => i.complete && i.naturalWidth > 0)"
    )
    skills = api(server["base"], "/skills")
    assert page.locator(".card").count() == len(skills["codes"]) >= 1
    assert page.locator("#empty").is_hidden()
    # "drawer" was logged with the codes of the episode: it is among the first card's words or examples.
    assert "drawer" in page.text_content("#gallery")
    # the heatmaps: the server's clustered order, each cell's count on hover, a colour bar to the largest share
    matrix = api(server["base"], "/skills/matrix")
    page.wait_for_selector("#heat-words table.heat-table td.heat-cell")
    assert page.locator("#heat-words tbody th").all_text_contents() == matrix["words"]["rows"]
    assert page.locator("#heat-words thead .chip").all_text_contents() == [
        str(c) for c in matrix["words"]["codes"]
    ]
    word, code, count = (
        matrix["words"]["rows"][0],
        matrix["words"]["codes"][0],
        matrix["words"]["counts"][0][0],
    )
    cell = page.locator("#heat-words tbody tr").first.locator("td.heat-cell").first
    cell.hover()
    assert cell.get_attribute("title").startswith(f"{word} with code {code}: {count} (")
    shares = [n / sum(row) for row in matrix["words"]["counts"] for n in row]
    top = page.text_content("#heat-words .heat-top")
    assert top.endswith("% of a row's uses") and abs(float(top.split("%")[0]) - max(shares) * 100) <= 0.5
    assert page.locator("#heat-tasks tbody th").all_text_contents() == matrix["tasks"]["rows"]
    for table in ("#heat-words table", "#heat-tasks table"):  # every code column in view, no sideways scroll
        right = page.evaluate(f"() => document.querySelector('{table}').getBoundingClientRect().right")
        assert right <= page.viewport_size["width"], (table, right)
    page.wait_for_function(
        "() => { const i = document.getElementById('codebook'); return i.complete && i.naturalWidth > 0; }"
    )
    png = page.get_attribute("#matrix-words-png", "href")
    assert api_bytes(server["base"], png)[:8] == b"\x89PNG\r\n\x1a\n"
    assert not page.js_errors, page.js_errors
    page.screenshot(path=os.path.join(artifacts_dir, "skills.png"), full_page=True)


def test_bad_input_shows_server_errors_as_text(page, server):
    page.goto(server["base"] + "/live")
    page.wait_for_selector("#task option[value='open_drawer']", state="attached")

    # An empty instruction: the server refuses it and the page says what the server said.
    page.fill("#instruction", "")
    with page.expect_response(lambda r: r.url.endswith("/episodes") and r.request.method == "POST") as posted:
        page.click("#run")
    assert posted.value.status == 422
    detail = posted.value.json()["detail"]
    page.wait_for_function("() => document.querySelector('#error').textContent.trim().length > 0")
    shown = page.text_content("#error")
    for message in [detail] if isinstance(detail, str) else [item["msg"] for item in detail]:
        assert message in shown, (message, shown)

    # Markup in an instruction that matches no task: echoed back in the error, as text.
    page.fill("#instruction", XSS)
    with page.expect_response(lambda r: r.url.endswith("/episodes") and r.request.method == "POST") as posted:
        page.click("#run")
    assert posted.value.status == 422
    page.wait_for_function("text => document.querySelector('#error').textContent.includes(text)", arg=XSS)

    # Markup in an instruction that runs: shown as text in the run panel.
    page.fill("#instruction", f"open the top drawer {XSS}")
    page.fill("#max-steps", "1")
    with page.expect_response(lambda r: r.url.endswith("/episodes") and r.request.method == "POST") as posted:
        page.click("#run")
    assert posted.value.status == 202, posted.value.text()
    server["episodes"]["xss"] = posted.value.json()["id"]
    page.wait_for_function("text => document.querySelector('#run-info').textContent.includes(text)", arg=XSS)
    page.wait_for_timeout(300)  # an injected onerror would have fired by now
    assert page.locator("img[src='x']").count() == 0
    assert page.dialogs == []
    assert page.text_content("#error") == ""
    assert not page.js_errors, page.js_errors
    wait_episode(server["base"], server["episodes"]["xss"])  # no later test sees it still logging


def test_episodes_page_lists_the_episode(page, server, artifacts_dir):
    episode_id = finished_episode(server)
    page.goto(server["base"] + "/live")
    page.click("nav >> text=Episodes")  # the nav leads to the Episodes page
    page.wait_for_selector(f"#episodes tbody tr[data-id='{episode_id}']")
    row = page.locator(f"#episodes tbody tr[data-id='{episode_id}']")
    cells = row.locator("td").all_text_contents()
    assert cells[0] == str(episode_id)
    assert cells[1] == "open_drawer" and cells[2] == "open the top drawer" and cells[3] == "live"
    assert cells[5].startswith(("success", "failure")), cells
    if "xss" in server["episodes"]:  # the instruction with markup is a plain table cell
        xss_row = page.locator(f"#episodes tbody tr[data-id='{server['episodes']['xss']}']")
        assert XSS in xss_row.locator("td.instruction").text_content()
        assert page.locator("img[src='x']").count() == 0

    # Filters go to the server: a task with no episodes empties the table.
    page.select_option("#filter-task", "turn_tap")
    page.wait_for_selector("#empty", state="visible")
    assert page.locator("#episodes tbody tr").count() == 0
    page.select_option("#filter-task", "open_drawer")
    page.wait_for_selector(f"#episodes tbody tr[data-id='{episode_id}']")

    # A row opens the episode: its steps with frames, and "open in 3D" loads the viewer.
    row = page.locator(f"#episodes tbody tr[data-id='{episode_id}']")
    row.click()
    page.wait_for_selector("#detail-steps .step")
    episode = api(server["base"], f"/episodes/{episode_id}")
    assert page.locator("#detail-steps .step[data-t]").count() == len(episode["steps"])
    page.locator("#detail-steps .step button", has_text="open in 3D").first.click()
    page.wait_for_function("() => document.querySelector('#viewer').src.startsWith('http')")
    view = page.evaluate("() => sessionStorage.getItem('experact-viewer-view')")  # this tab's own view
    viewer_url = api(server["base"], "/viewer/show", {"episode_id": episode_id, "t": 0, "view": view})[
        "viewer_url"
    ]
    assert page.get_attribute("#viewer", "src") == viewer_url and f"/view/{view}" in viewer_url
    assert page.text_content("#error") == ""
    assert page.dialogs == []
    assert not page.js_errors, page.js_errors
    page.screenshot(path=os.path.join(artifacts_dir, "episodes.png"), full_page=True)


def expect_banner(page):
    """The banner names the model and warns that the agent is untrained and the text tower random."""
    page.wait_for_selector("#banner .tag.warning")
    banner = page.text_content("#banner")
    assert "model: tiny" in banner, banner
    assert "untrained agent" in page.locator("#banner .tag.warning").all_text_contents()


def test_api_docs_render_with_the_network_off_and_every_page_links_them(page, server):
    base = server["base"]
    outside, missing = [], []

    def route(route):  # nothing but the server itself may be reached, as on a machine offline
        if route.request.url.startswith(base):
            return route.continue_()
        outside.append((route.request.resource_type, route.request.url))
        return route.abort()

    page.route("**/*", route)
    page.on(
        "response",
        lambda r: (
            missing.append(r.url)
            if r.status >= 400
            and r.url.startswith((f"{base}/static-docs", f"{base}/favicon", f"{base}/docs", f"{base}/redoc"))
            else None
        ),
    )
    page.goto(base + "/docs")
    page.wait_for_selector(".swagger-ui .info .title")
    assert "Ex-PerAct workbench" in page.text_content(".swagger-ui .info .title")
    page.wait_for_selector("text=/predict")  # the operations, read from /openapi.json
    page.goto(base + "/redoc")
    page.wait_for_selector("text=Ex-PerAct workbench")
    page.wait_for_selector("text=/predict")
    for path in ("/", "/live", "/episodes"):
        page.goto(base + path)
        assert page.locator("nav a", has_text="API docs").get_attribute("href") == "/docs"
        # the banner says which text encoder the agent reads (the untrained tiny agent: MiniLM)
        page.wait_for_selector("#banner .tag >> text=text encoder: all-MiniLM-L6-v2 (pretrained)")
    # the one thing asked of the network is ReDoc's "powered by" logo, an image the page does without
    assert all(kind == "image" for kind, _ in outside), outside
    assert not missing, missing  # every docs asset and the favicon served locally
    assert not page.js_errors, page.js_errors


def test_live_says_how_auto_matched_and_refuses_what_names_no_task(page, server):
    page.goto(server["base"] + "/live")
    page.select_option("#task", "auto")
    page.fill("#max-steps", "1")
    page.fill("#instruction", "make me a sandwich on the table")
    with page.expect_response(lambda r: r.url.endswith("/episodes") and r.request.method == "POST") as posted:
        page.click("#run")
    assert posted.value.status == 422
    page.wait_for_function("() => document.querySelector('#error').textContent.includes('did you mean')")
    assert "names a task" in page.text_content("#error")

    page.fill("#instruction", "make a stack of three red blocks")
    with page.expect_response(lambda r: r.url.endswith("/episodes") and r.request.method == "POST") as posted:
        page.click("#run")
    assert posted.value.status == 202, posted.value.text()
    answer = posted.value.json()
    assert answer["task"] == "stack_blocks" and answer["variation_instruction"] == "stack 3 red blocks"
    assert answer["match"]["runner_up"]["task"] != "stack_blocks"
    page.wait_for_function(
        "() => document.querySelector('#run-info').textContent.includes('stack 3 red blocks')"
    )
    info = page.text_content("#run-info")
    assert "score" in info and "runner-up" in info and '"stack"' in info
    assert not page.js_errors, page.js_errors
    wait_episode(server["base"], answer["id"])  # no later test sees it still logging


def test_a_live_episode_has_a_link_that_survives_a_reload(page, server):
    episode_id = finished_episode(server)
    episode = api(server["base"], f"/episodes/{episode_id}")
    page.goto(f"{server['base']}/live?episode={episode_id}")
    page.wait_for_function(
        "id => document.querySelector('#run-title').textContent === `Episode #${id}`", arg=episode_id
    )
    page.wait_for_function("() => document.querySelector('#outcome').textContent.trim().length > 0")
    assert page.locator("#steps .step").count() == len(episode["steps"])
    assert page.input_value("#instruction") == episode["instruction"]
    assert f'"{episode["variation_instruction"]}"' in page.text_content("#run-info")
    page.reload()  # the page's own URL names it
    page.wait_for_function(
        "id => document.querySelector('#run-title').textContent === `Episode #${id}`", arg=episode_id
    )
    page.goto(f"{server['base']}/history")  # the page's old address leads to it
    assert page.url == f"{server['base']}/episodes"
    page.locator(f"#episodes tbody tr[data-id='{episode_id}']").click()
    live_link = page.locator("#detail-title").get_by_role("link", name="open on the Live page")
    assert live_link.get_attribute("href") == f"/live?episode={episode_id}"
    page.goto(f"{server['base']}/live?episode=999999")
    page.wait_for_function("() => document.querySelector('#error').textContent.includes('no episode 999999')")
    assert not page.js_errors, page.js_errors


def test_a_step_shows_all_four_cameras_and_the_episode_plays_as_a_film(page, server, artifacts_dir):
    episode_id = finished_episode(server)
    episode = api(server["base"], f"/episodes/{episode_id}")
    cameras = ["front", "left_shoulder", "right_shoulder", "wrist"]
    assert list(episode["steps"][0]["frame_urls"]) == cameras and list(episode["final_frame_urls"]) == cameras
    page.goto(f"{server['base']}/live?episode={episode_id}")
    page.wait_for_function("() => document.querySelector('#outcome').textContent.trim().length > 0")

    # a step's picture opens its four cameras, every one a real image, larger than the thumbnail
    page.locator("#steps .step .frame-button").first.click()
    page.wait_for_function("""() => {
        const images = [...document.querySelectorAll('dialog.cameras-dialog img')];
        return images.length === 4 && images.every((i) => i.complete && i.naturalWidth > 0);
    }""")
    assert page.locator("dialog.cameras-dialog figcaption").all_text_contents() == [
        "front",
        "left shoulder",
        "right shoulder",
        "wrist",
    ]
    assert page.locator("dialog.cameras-dialog img").first.bounding_box()["width"] > 200
    page.screenshot(path=os.path.join(artifacts_dir, "live-cameras.png"))
    page.keyboard.press("Escape")
    page.wait_for_selector("dialog.cameras-dialog", state="detached")

    # the film: a step counter, play runs through every frame to the observation after the last step
    steps = len(episode["steps"])
    counter = page.locator("#film .film-counter")
    assert counter.text_content() == f"step 0 of {steps} (0..{steps - 1})"
    page.select_option("#film .film-camera", "wrist")
    assert page.get_attribute("#film .film-image", "src").endswith(
        f"/episodes/{episode_id}/frames/0/wrist.png"
    )
    page.click("#film .film-play")
    page.wait_for_function(
        "() => document.querySelector('#film .film-counter').textContent.startsWith('after the last')",
        timeout=(steps + 2) * 2000,
    )
    assert page.get_attribute("#film .film-image", "src").endswith(f"/frames/{steps}/wrist.png")
    assert page.text_content("#film .film-play") == "play"  # it stops at the end
    page.evaluate("""() => { const s = document.querySelector('#film .film-slider');
                             s.value = '0'; s.dispatchEvent(new Event('input')); }""")
    assert counter.text_content() == f"step 0 of {steps} (0..{steps - 1})"
    assert not page.js_errors, page.js_errors


def test_lists_and_badges_follow_the_log_without_a_reload(page, server):
    finished_episode(server)  # the Skills page has codes to show
    page.goto(server["base"] + "/")
    page.wait_for_selector("article.card")
    summary = page.text_content("#summary")
    history = page.context.new_page()  # a second tab on the Episodes page, also never reloaded
    history.goto(server["base"] + "/episodes")
    history.wait_for_selector("#episodes tbody tr")
    answer = api(
        server["base"], "/episodes", {"instruction": "open the bottom drawer", "task": "auto", "max_steps": 2}
    )
    history.wait_for_selector(f"#episodes tbody tr[data-id='{answer['id']}']", timeout=30_000)
    wait_episode(server["base"], answer["id"])
    page.wait_for_function(
        "before => document.querySelector('#summary').textContent !== before", arg=summary, timeout=30_000
    )  # more logged uses of the codes
    expect(page.locator("#queue-badge")).to_have_text("workers: 2, queued: 0")
    history.wait_for_function(
        "id => document.querySelector(`#episodes tbody tr[data-id='${id}'] td:nth-child(5)`).textContent === 'finished'",
        arg=answer["id"],
        timeout=30_000,
    )
    history.close()
    assert not page.js_errors, page.js_errors


def test_a_step_and_a_code_have_links_that_restore_them(page, server):
    episode_id = finished_episode(server)
    episode = api(server["base"], f"/episodes/{episode_id}")
    last = len(episode["steps"]) - 1
    page.goto(f"{server['base']}/live?episode={episode_id}&t={last}&view=3d")
    page.wait_for_selector(f"#steps .step.selected[data-t='{last}']")
    page.wait_for_function("() => document.querySelector('#viewer').src.startsWith('http')")  # its 3D view
    steps = len(episode["steps"])
    # one numbering: the film, the step's own line and the 3D viewer say the same for one step
    assert page.text_content("#film .film-counter") == f"step {last} of {steps} (0..{steps - 1})"
    assert page.text_content(f"#steps .step[data-t='{last}'] .t") == f"step {last}"
    assert page.url.endswith(f"/live?episode={episode_id}&t={last}&view=3d")
    href = page.locator("#steps .step[data-t='0'] a.step-link").get_attribute("href")
    assert href == f"/live?episode={episode_id}&t=0"
    page.goto(f"{server['base']}/episodes?episode={episode_id}&t={last}")  # the Episodes page opens it too
    page.wait_for_selector(f"#detail-steps .step.selected[data-t='{last}']")
    assert f"Episode #{episode_id}" in page.text_content("#detail-title")
    code = next(s["skill_code"] for s in episode["steps"] if s["skill_code"] is not None)
    page.goto(f"{server['base']}/?code={code}")
    page.wait_for_selector(f"article.card.selected[data-code='{code}']")
    assert page.locator("article.card.selected").count() == 1
    assert not page.js_errors, page.js_errors


def test_the_skills_page_counts_the_uses_the_reader_picks(page, server):
    finished_episode(server)
    page.goto(server["base"] + "/")
    page.wait_for_selector("article.card")

    def shows(source):
        expected = api(server["base"], f"/skills?source={source}")["codes"]
        if expected:  # the gallery redrawn from that source's counts
            page.wait_for_function(
                """([n, source]) => {
                const cards = document.querySelectorAll('article.card');
                const cloud = document.querySelector('article.card img.wordcloud');
                return cards.length === n && cloud && cloud.getAttribute('src').includes(`source=${source}&`);
            }""",
                arg=[len(expected), source],
            )
            assert page.locator("article.card").first.get_attribute("data-code") == str(expected[0]["code"])
            assert page.locator("#empty").is_hidden()
        else:  # no uses of that kind logged: said (naming the source), not an empty gallery without a word
            name = page.locator(f"#source option[value='{source}']").text_content()
            page.wait_for_function(
                "name => document.querySelector('#summary').textContent.endsWith(`by ${name}`)", arg=name
            )
            page.wait_for_selector("#empty", state="visible")
            assert page.locator("article.card").count() == 0

    for source in ("predict", "eval", "all", "episodes"):
        page.select_option("#source", source)
        shows(source)

    # An answer for a filter the reader has left arrives after the one now picked: it draws nothing.
    held = []
    late = lambda url: "/skills?source=predict" in url  # noqa: E731
    page.route(late, held.append)
    page.select_option("#source", "predict")
    for _ in range(100):  # until the request reaches the route
        if held:
            break
        page.wait_for_timeout(50)
    assert len(held) == 1
    page.select_option("#source", "all")
    shows("all")
    with page.expect_event("requestfinished", lambda r: late(r.url)):
        held[0].continue_()
    page.unroute(late)
    page.evaluate("() => new Promise((done) => setTimeout(done, 200))")  # the page's handlers run after it
    shows("all")
    assert not page.js_errors, page.js_errors


def test_two_tabs_keep_different_3d_views(browser, server):
    """Each tab's "open in 3D" fills its own view: the tab opened second does not change the first."""
    first_id = finished_episode(server)
    second_id = api(
        server["base"],
        "/episodes",
        {"instruction": "turn the tap on the left", "task": "auto", "max_steps": 1},
    )["id"]
    wait_episode(server["base"], second_id)
    tabs = [browser.new_context(viewport={"width": 1280, "height": 1000}).new_page() for _ in range(2)]
    try:
        for tab, episode_id in zip(tabs, (first_id, second_id)):
            tab.goto(f"{server['base']}/live?episode={episode_id}&t=0&view=3d")
            tab.wait_for_function("() => document.querySelector('#viewer').src.startsWith('http')")
        views = [tab.frame_locator("#viewer") for tab in tabs]
        views[1].locator(f"text=episode {second_id}: turn the tap on the left").wait_for(timeout=30_000)
        views[0].locator(f"text=episode {first_id}: open the top drawer").wait_for(
            timeout=30_000
        )  # still its own
        assert tabs[0].get_attribute("#viewer", "src") != tabs[1].get_attribute("#viewer", "src")
        tabs[0].reload()  # a reload keeps the tab's view
        tabs[0].wait_for_function("() => document.querySelector('#viewer').src.startsWith('http')")
        tabs[0].frame_locator("#viewer").locator(f"text=episode {first_id}: open").wait_for(timeout=30_000)
        assert views[1].locator(f"text=episode {first_id}:").count() == 0
    finally:
        for tab in tabs:
            tab.context.close()


def test_a_probe_answers_in_view_with_every_column_and_a_reading_from_its_numbers(
    page, server, artifacts_dir
):
    episode_id = finished_episode(server)
    page.goto(f"{server['base']}/live?episode={episode_id}")
    page.wait_for_selector("#steps .step .probe-button")
    page.locator("#steps .step .probe-button").first.click()
    page.wait_for_selector("#probe table.probe-words", timeout=120_000)
    box = page.locator("#probe").bounding_box()
    viewport = page.viewport_size
    assert box["y"] < viewport["height"] and box["y"] + 40 > 0, box  # its answer in view, not pages below
    for table in ("probe-codes", "probe-words"):  # every column shows (the table fits the page's width)
        width = page.evaluate(f"() => document.querySelector('table.{table}').getBoundingClientRect().right")
        assert width <= viewport["width"], (table, width)
    text = page.text_content("#probe")
    assert "null" not in text and "acros s" not in text
    assert "changes it most:" in page.text_content("#probe .reading")
    page.screenshot(path=os.path.join(artifacts_dir, "probe.png"))
    assert not page.js_errors, page.js_errors


def test_a_colour_no_variation_has_is_said_before_the_run_and_kept_with_it(page, server):
    page.goto(server["base"] + "/live")
    page.fill("#instruction", "hit the red button")
    page.select_option("#task", "auto")
    page.fill("#max-steps", "1")
    with page.expect_response(lambda r: r.url.endswith("/episodes") and r.request.method == "POST") as posted:
        page.click("#run")
    answer = posted.value.json()
    assert any("'red'" in w and "no push_buttons variation has it" in w for w in answer["warnings"])
    page.wait_for_selector("#run-warnings li")
    assert "'red'" in page.text_content("#run-warnings")
    assert "score:" in page.text_content("#match-meaning")
    wait_episode(server["base"], answer["id"])
    page.goto(
        f"{server['base']}/live?episode={answer['id']}"
    )  # reopened: the warning and the score's meaning stay
    page.wait_for_selector("#run-warnings li")
    assert "'red'" in page.text_content("#run-warnings") and "of 1" in page.text_content("#run-info")
    assert not page.js_errors, page.js_errors


def test_one_step_has_one_number_in_the_list_the_film_and_the_viewer(page, server):
    episode_id = finished_episode(server)
    episode = api(server["base"], f"/episodes/{episode_id}")
    steps, t = len(episode["steps"]), len(episode["steps"]) - 1
    page.goto(f"{server['base']}/live?episode={episode_id}&t={t}&view=3d")
    page.wait_for_selector(f"#steps .step.selected[data-t='{t}']")
    assert page.text_content(f"#steps .step[data-t='{t}'] .t") == f"step {t}"
    assert page.text_content("#film .film-counter") == f"step {t} of {steps} (0..{steps - 1})"
    page.frame_locator("#viewer").locator(f"text=step {t} of {steps} (0..{steps - 1})").wait_for(
        timeout=30_000
    )
    page.keyboard.press("ArrowLeft")  # the arrow keys step through, in the same numbering
    if t > 0:
        page.wait_for_selector(f"#steps .step.selected[data-t='{t - 1}']")
        assert page.text_content("#film .film-counter") == f"step {t - 1} of {steps} (0..{steps - 1})"
    page.locator("#timeline .chip").first.click()  # a chip opens its step
    page.wait_for_selector("#steps .step.selected[data-t='0']")
    assert not page.js_errors, page.js_errors


def test_every_view_is_in_its_url_and_restored_from_it(page, server):
    episode_id = finished_episode(server)
    episode = api(server["base"], f"/episodes/{episode_id}")
    t = len(episode["steps"]) - 1
    page.goto(f"{server['base']}/episodes?episode={episode_id}&t={t}")
    page.wait_for_selector(f"#detail-steps .step.selected[data-t='{t}']")
    assert f"t={t}" in page.url and f"episode={episode_id}" in page.url  # kept after the page rewrote it
    page.goto(f"{server['base']}/?source=all&weighting=count")
    page.wait_for_selector("article.card")
    assert page.input_value("#source") == "all" and page.input_value("#weighting") == "count"
    page.select_option("#weighting", "specific")
    assert "weighting=specific" in page.url and "source=all" in page.url
    other = api(
        server["base"],
        "/episodes",
        {
            "instruction": "open the top drawer",
            "task": "open_drawer",
            "variation": episode["variation"],
            "seed": episode["seed"],
            "max_steps": 1,
        },
    )
    wait_episode(server["base"], other["id"])
    page.goto(f"{server['base']}/live?episode={episode_id}&compare={other['id']}")
    page.wait_for_selector("#compare-section:not(.hidden) .column")
    assert page.locator("#compare .column").count() == 2 and f"#{other['id']}" in page.text_content(
        "#compare"
    )
    assert not page.js_errors, page.js_errors


def test_an_exported_episode_loads_back_with_the_same_steps(page, server):
    episode_id = finished_episode(server)
    page.goto(f"{server['base']}/episodes?episode={episode_id}")
    page.wait_for_selector("#export-json")
    with page.expect_download() as download:
        page.click("#export-json")
    import json as json_module

    exported = json_module.loads(open(download.value.path()).read())
    logged = api(server["base"], f"/episodes/{episode_id}")
    assert [s["t"] for s in exported["steps"]] == [s["t"] for s in logged["steps"]]
    assert [s["skill_code"] for s in exported["steps"]] == [s["skill_code"] for s in logged["steps"]]
    assert [s["action"] for s in exported["steps"]] == [s["action"] for s in logged["steps"]]
    assert set(exported["frames"]["0"]) == {"front", "left_shoulder", "right_shoulder", "wrist"}
    assert not page.js_errors, page.js_errors


def test_a_refusal_offers_its_suggestions_as_buttons(page, server, artifacts_dir):
    page.goto(server["base"] + "/live")
    page.fill("#instruction", "make me a sandwich")
    page.select_option("#task", "auto")
    page.fill("#max-steps", "2")
    page.click("#run")
    page.wait_for_selector("#error .suggestion")
    suggestions = page.locator("#error .suggestion")
    assert suggestions.count() == 3
    page.screenshot(path=os.path.join(artifacts_dir, "refusal.png"))
    first = suggestions.first.text_content()
    with page.expect_response(lambda r: r.url.endswith("/episodes") and r.request.method == "POST") as posted:
        suggestions.first.click()
    assert posted.value.status == 202 and page.input_value("#instruction") == first
    wait_episode(server["base"], posted.value.json()["id"])
    assert not page.js_errors, page.js_errors
