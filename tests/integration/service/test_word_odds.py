"""The Skills API sizing word clouds by specificity, through the app."""


def test_the_skills_api_sizes_clouds_by_specificity_with_counts_as_a_toggle(tmp_path):
    from fastapi.testclient import TestClient

    from backend.service.app import create_app
    from backend.service.settings import Settings
    from db import Store

    db_url = f"sqlite:///{tmp_path / 'log.db'}"
    store = Store(db_url)
    action = {"position": [0.1, 0.2, 0.3], "quaternion": [0, 0, 0, 1], "gripper_open": True}
    for _ in range(20):
        store.add_prediction("push the maroon button", 0, action, {}, 1.0)
        store.add_prediction("push the blue button", 1, action, {}, 1.0)
    store.close()
    app = create_app(Settings(db_url=db_url, untrained_config="tiny", viewer=False, workers=1))
    with TestClient(app) as client:
        assert client.get("/skills").json()["codes"] == []  # /predict's uses are apart unless mixed in
        cards = {
            card["code"]: card for card in client.get("/skills", params={"source": "all"}).json()["codes"]
        }
        assert cards[0]["specific_words"][0][0] == "maroon" and cards[1]["specific_words"][0][0] == "blue"
        assert {"push", "button"} <= {w for w, _ in cards[0]["top_words"]}  # raw counts: the shared words too
        assert "push" not in {w for w, _ in cards[0]["specific_words"]}  # said by both codes alike
        for weighting in ("specific", "count"):
            cloud = client.get(
                "/skills/0/wordcloud.svg", params={"weighting": weighting, "source": "predict"}
            )
            assert cloud.status_code == 200 and "maroon" in cloud.text
        assert (
            client.get("/skills/0/wordcloud.svg", params={"source": "predict"}).text
            == client.get(
                "/skills/0/wordcloud.svg", params={"weighting": "specific", "source": "predict"}
            ).text
        )  # the default


def test_skills_words_ranks_a_code_s_own_word_first_and_a_shared_word_last_per_source(tmp_path):
    from fastapi.testclient import TestClient

    from backend.service.app import create_app
    from backend.service.settings import Settings
    from db import Store

    db_url = f"sqlite:///{tmp_path / 'log.db'}"
    store = Store(db_url)
    action = {"position": [0.1, 0.2, 0.3], "quaternion": [0, 0, 0, 1], "gripper_open": True}
    for code in range(4):  # "slide" only ever with code 2; "block" with every code; "push" common too
        words = (
            "slide the block" if code == 2 else ["push the block", "lift the block", "push a block"][code % 3]
        )
        steps = [{"t": t, "skill_code": code, "action": action} for t in range(10)]
        store.record_episode("slide_block_to_color_target", words, "eval", steps, True, None, 1.0)
    store.add_prediction("turn the tap", 2, action, {}, 1.0)  # a /predict use of code 2
    store.add_prediction("turn the tap left", 2, action, {}, 1.0, forced=True)  # forced: counts nothing
    store.close()
    app = create_app(Settings(db_url=db_url, untrained_config="tiny", viewer=False, workers=1))
    with TestClient(app) as client:
        ranked = client.get("/skills/words", params={"rank": "specificity"}).json()
        assert ranked["rank"] == "specificity" and ranked["source"] == "episodes"
        own = ranked["codes"]["2"]
        assert (
            own[0]["word"] == "slide" and own[-1]["word"] == "block"
        )  # its own word first, the shared one last
        assert own[0]["count"] == 10 and own[0]["score"] > 0 >= own[-1]["score"]
        assert "tap" not in {row["word"] for row in own}  # /predict's uses are apart by default
        mixed = client.get("/skills/words", params={"source": "all"}).json()["codes"]["2"]
        assert {row["word"]: row["count"] for row in mixed}["tap"] == 1  # the forced one counted nothing
        assert "left" not in {row["word"] for row in mixed}
        by_count = client.get("/skills/words", params={"rank": "count", "source": "eval"}).json()["codes"][
            "2"
        ]
        assert [row["count"] for row in by_count] == sorted((row["count"] for row in by_count), reverse=True)
        assert client.get("/skills/words", params={"rank": "loud"}).status_code == 422
        assert client.get("/skills/words", params={"source": "nowhere"}).status_code == 422
