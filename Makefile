# Quick start: `make serve` runs the main job, `make test` runs the whole suite.
# Both create the virtual environment and install the project on first use.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: install serve lint test test-fast test-unit test-integration test-e2e bench agent table1 table1-c2f efficiency clean

$(BIN)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test,dev]'
	touch $@

install: $(BIN)/.installed

serve: install
	$(BIN)/experact serve

# ruff's lint and format check (pyproject.toml [tool.ruff]); `ruff format .` fixes the second.
lint: install
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

# The whole suite, all three tiers (tests/conftest.py): what CI runs (.ci/run).
test: install
	$(BIN)/python -m pytest -q

# One tier at a time. The unit tier (pure code, well under a minute) is the one to run while editing.
test-fast: install
	$(BIN)/python -m pytest -q -m unit

test-unit: test-fast

test-integration: install
	$(BIN)/python -m pytest -q -m integration

test-e2e: install
	$(BIN)/python -m pytest -q -m e2e

bench: install
	$(BIN)/experact bench sim

# The shipped default agent from nothing (backend/evaluation/recipe.py): collect, train, choose on the selection
# seeds, evaluate once on the report seeds, card and analysis, shipped to checkpoints/default; resumes where a
# killed run stopped.
agent: install
	$(BIN)/experact recipe default --out runs/recipe-default --ship checkpoints/default

# The paper's Table 1 on MiniLM (backend/lab/reproduce.py): every row at one budget (3,000 steps, half the
# recipe's) on the recipe's 80 demos, evaluated on the report seeds; then the random tower's multi-lang row
# on the same demos, budget and seeds. About 7 h on 2 cores; resumes row by row. Finished rows are kept in
# docs/table1 (committed), so a lost workspace loses only the row in training.
TABLE1 := --data runs/recipe-default/demos --budget 3000 --seed-set report
table1: install
	$(BIN)/experact reproduce $(TABLE1) --rows obs_only,obs_skill,obs_lang,peract,single_lang,multi_lang --out runs/table1 --keep docs/table1
	$(BIN)/experact reproduce $(TABLE1) --config cpu:text_encoder=clip-random --rows multi_lang --out runs/table1-random-tower \
		--keep docs/table1/random-tower

# The same rows on the shipped design (coarse-to-fine voxels, a U-Net coarse level), at the same budget, demos and
# seeds, beside the Perceiver's (docs/table1/c2f-unet). About 4 h on 2 cores; resumes row by row.
table1-c2f: install
	$(BIN)/experact reproduce $(TABLE1) --config c2f-unet --rows obs_only,obs_skill,obs_lang,peract,single_lang,multi_lang \
		--out runs/table1-c2f-unet --keep docs/table1/c2f-unet

# Which bottom level learns most per CPU-hour (docs/benchmarks.md): each design trained alone on the recipe's
# 80 demos for 180 minutes, a cosine schedule sized to end there, its weights kept after 20, 60 and 180
# minutes, each snapshot evaluated once on 10 selection episodes a task (collisions ignored). Resumes.
CURVE := --data runs/recipe-default/demos --minutes 180 --snapshot-minutes 20,60,180 --resume
# steps sized so each design's cosine ends near 180 minutes at its measured step time (0.42 and 0.44 s), a little past it
# (the U-Net run keeps c2f's schedule, so the two compare step for step; at 0.54 s a step it ends past 180 minutes)
efficiency: install
	$(BIN)/experact collect --tasks all --demos 10 --out runs/recipe-default/demos --workers 2
	$(BIN)/experact train --config views:steps=26500 $(CURVE) --out runs/curve/views
	$(BIN)/experact train --config c2f:steps=25000 $(CURVE) --out runs/curve/c2f
	$(BIN)/experact train --config c2f-unet $(CURVE) --out runs/curve/c2f-unet
	$(BIN)/experact train --config c2f-unet-hover $(CURVE) --out runs/curve/c2f-unet-hover
	$(BIN)/experact efficiency --run views=runs/curve/views --run c2f=runs/curve/c2f --run c2f-unet=runs/curve/c2f-unet \
		--run c2f-unet-hover=runs/curve/c2f-unet-hover --out docs/efficiency

clean:
	rm -rf $(VENV) *.egg-info .pytest_cache
