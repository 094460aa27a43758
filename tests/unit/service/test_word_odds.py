"""Word specificity (backend/service/word_odds.py): log-odds z-scores."""

from backend.service.word_odds import log_odds_z, specific_words


def test_a_word_every_code_uses_alike_is_not_specific_and_a_codes_own_word_is():
    counts = {
        0: {"push": 40, "button": 40, "maroon": 30, "blue": 2},
        1: {"push": 40, "button": 40, "blue": 30, "maroon": 2},
        2: {"open": 40, "drawer": 40, "top": 25},
    }
    z = log_odds_z(counts)
    assert z[0]["maroon"] > 3 and z[1]["blue"] > 3  # what tells the two button codes apart
    assert z[0]["maroon"] > z[0]["button"] and z[1]["blue"] > z[1]["button"]
    assert z[0]["open"] < 0  # never used by code 0
    assert [w for w, _ in specific_words(counts, 0)][0] == "maroon"
    assert all(counts[2].get(w) for w, _ in specific_words(counts, 2))  # only words the code used


def test_a_word_seen_twice_is_not_called_specific_by_chance():
    counts = {0: {"push": 200, "rare": 2}, 1: {"push": 200}}
    z = log_odds_z(counts)
    assert z[0]["rare"] < 1.5  # the prior keeps two sightings modest
    assert log_odds_z({}) == {} and log_odds_z({0: {}}) == {0: {}}
