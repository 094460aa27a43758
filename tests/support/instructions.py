"""Typed instructions the task matcher must understand, by its words alone and with the encoder."""

UNDERSTOOD = [  # (typed, the task, the variation's instruction)
    ("make a stack of three red blocks", "stack_blocks", "stack 3 red blocks"),
    ("open the highest drawer", "open_drawer", "open the top drawer"),
    ("could you pull the top drawer open", "open_drawer", "open the top drawer"),
    ("put the lid on the green jar", "close_jar", "close the green jar"),
    ("take the steak off the grill", "meat_off_grill", "take the steak off the grill"),
]


def assert_understood(match, task: str, variation_text: str, method: str) -> None:
    assert (match.task, match.instruction) == (task, variation_text)
    assert match.method == method
    assert (
        match.runner_up is not None and match.runner_up.task != task and match.runner_up.score < match.score
    )
