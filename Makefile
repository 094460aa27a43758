# Quick start: `make serve` runs the main job, `make test` runs the whole suite.
# Both create the virtual environment and install the project on first use.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: install serve test bench clean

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

bench: install
	$(BIN)/experact bench sim

clean:
	rm -rf $(VENV) *.egg-info .pytest_cache
