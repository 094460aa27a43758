"""An evaluation's summary (backend/evaluation/summary.py): the stuck rule, the table, the interval."""

from backend.evaluation.rollout import AgentSpec, EpisodeResult
from backend.evaluation.summary import summarize, to_markdown, wilson_interval


def test_an_agent_repeating_its_position_is_counted_stuck():
    def episode(positions, success=False):
        actions = [
            {
                "position": list(p),
                "quaternion": [0, 0, 0, 1],
                "gripper_open": True,
                "ignore_collisions": False,
            }
            for p in positions
        ]
        return EpisodeResult(
            task="close_jar",
            seed=1,
            success=success,
            failure=None if success else "max_steps",
            steps=len(actions),
            actions=actions,
        )

    here, there = (0.2, 0.0, 0.9), (0.2, 0.2, 0.9)
    nudged = (0.21, 0.01, 0.9)  # within 3 cm of `here`: the same place for a 3.1 cm voxel grid
    results = [
        episode([there, here, nudged, here, here]),  # three repeats in a row after arriving: stuck
        episode([here, here, there, here, here, there]),  # never three in a row
        episode([there, here, here, here, here], success=True),  # a success is not a failure to count
    ]
    summary = summarize(results, AgentSpec("random"))
    assert summary["tasks"]["close_jar"]["stuck"] == 1
    table = to_markdown(summary)
    assert "| stuck |" in table and "| close_jar | 33% |" in table and table.splitlines()[2].endswith("| 1 |")


def test_wilson_interval():
    low, high = wilson_interval(25, 25)
    assert high == 1.0 and 0.86 < low < 0.87
    assert wilson_interval(0, 25)[0] == 0.0
