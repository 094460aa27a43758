"""Two agents side by side in the browser: the Live page runs one instruction and seed on both,
the Skills page shows either one's codes (`experact serve --checkpoint A --checkpoint B`)."""

import os

import pytest

from tests.support.serving import api, running_server

pytestmark = [
    pytest.mark.skipif(
        not os.path.exists("/usr/bin/chromium"),
        reason="/usr/bin/chromium is missing: the browser tests need Debian's chromium",
    ),
]


@pytest.fixture(scope="module")
def server(tmp_path_factory, tiny_checkpoint):
    tmp = tmp_path_factory.mktemp("two-agents")
    paths = [
        tiny_checkpoint(tmp / name / "checkpoint.pt", seed) for name, seed in (("left", 1), ("right", 2))
    ]
    with running_server(
        tmp, "--checkpoint", str(paths[0]), "--checkpoint", str(paths[1]), "--workers", "1", "--no-viewer"
    ) as served:
        yield served


def test_the_live_page_runs_one_instruction_on_both_agents_and_skills_shows_either(
    browser, server, artifacts_dir
):
    page = browser.new_context(viewport={"width": 1280, "height": 1000}).new_page()
    errors = []
    page.on("pageerror", lambda error: errors.append(str(error)))
    try:
        page.goto(server["base"] + "/live")
        page.wait_for_selector("#agent-label:not(.hidden)")
        assert (
            page.locator("#agent option")
            .all_inner_texts()[0]
            .startswith("left (Perceiver over one voxel grid, tiny-multi_lang")
        )
        assert page.locator("#agent option").count() == 2
        page.fill("#instruction", "open the top drawer")
        page.fill("#max-steps", "2")
        page.select_option("#agent", "right")
        page.check("#every-agent")
        page.click("#run")
        columns = page.locator("#compare .column")
        columns.nth(1).wait_for(timeout=30_000)
        headings = columns.locator("h3").all_inner_texts()
        assert [h.split(": ")[1] for h in headings] == ["agent right", "agent left"]
        page.wait_for_function(
            "() => [...document.querySelectorAll('#compare .column .outcome')]"
            ".every((o) => o.textContent !== '')",
            timeout=120_000,
        )
        episodes = {item["agent"]: item for item in api(server["base"], "/episodes")["items"]}
        assert set(episodes) == {"left", "right"} and episodes["left"]["seed"] == episodes["right"]["seed"]
        page.screenshot(path=os.path.join(artifacts_dir, "live-two-agents.png"), full_page=True)

        page.goto(server["base"] + "/?agent=left")
        page.wait_for_selector("#gallery .card")
        assert page.locator("#agent").input_value() == "left"
        left = api(server["base"], "/skills?agent=left")["codes"]
        assert page.locator("#gallery .card").count() == len(left)
        page.select_option("#agent", "right")
        page.wait_for_function("() => location.search.includes('agent=right')")
        right = api(server["base"], "/skills?agent=right")["codes"]
        page.wait_for_function(
            """n => {  // redrawn: the right agent's number of cards, each cloud of that agent
            const clouds = [...document.querySelectorAll('#gallery .card img.wordcloud')];
            return document.querySelectorAll('#gallery .card').length === n
                && clouds.length > 0 && clouds.every((c) => c.getAttribute('src').includes('agent=right'));
        }""",
            arg=len(right),
        )
        drawn = [card.get_attribute("data-code") for card in page.locator("#gallery .card").all()]
        assert drawn == [str(entry["code"]) for entry in right]
        assert not errors, errors
    finally:
        page.context.close()
