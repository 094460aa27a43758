# Quick start: `make serve` runs the main job, `make test` runs the whole suite.
# Both create the virtual environment and install the project on first use.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: install serve test test-unit bench agent clean

$(BIN)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $@

install: $(BIN)/.installed

serve: install
	$(BIN)/experact serve

test: install
	$(BIN)/python -m pytest -q

# The unit tier: everything but the slow tests (tests/conftest.py), under a minute.
test-unit: install
	$(BIN)/python -m pytest -q -m "not slow"

bench: install
	$(BIN)/experact bench sim

# The shipped agent from nothing (backend/recipe.py): collect, train, choose on the selection
# seeds, evaluate once on the report seeds, card; resumes where a killed run stopped.
agent: install
	$(BIN)/experact recipe default --out runs/recipe-default --ship checkpoints/default

clean:
	rm -rf $(VENV) *.egg-info .pytest_cache
