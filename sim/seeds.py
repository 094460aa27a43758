"""Every seed range the project uses, in one place.

A seed fixes a layout (and the physics), so a range is a set of layouts. Choices (recipe,
readout, priors, checkpoints) are made on SELECTION; the figure reported for an agent is on
REPORT, which no choice ever saw, evaluated once at the end; live episodes from the dashboard
draw from LIVE. Training demos use seeds from TRAIN up (demo i: seed i, its retries i + 10,000 k).
"""

TRAIN = 0
SELECTION = 1_000_000  # `experact eval`'s default: every choice is made here
LIVE = 2_000_000  # live episodes (and, before the report set existed, a second check of choices)
REPORT = 3_000_000  # the reported figure: evaluated once, never used to choose

SEED_SETS = {"selection": SELECTION, "report": REPORT, "live": LIVE}
