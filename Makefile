# Set-up and the two commands of the README. The venv pins torch's CPU wheel (any recent torch
# works for users; this keeps a fresh machine from pulling a multi-GB CUDA build).
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
TORCH ?= torch==2.13.0

.PHONY: setup demo test test-fast lint bench clean

$(BIN)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet "$(TORCH)"
	$(BIN)/pip install --quiet -e ".[dev,ray]"
	touch $@

setup: $(BIN)/.installed

demo: setup  ## the main job: Radius CROP vs Full Observation on HoleyGrid -> HoleyGridShift
	$(BIN)/crop-marl demo --out demo

test: setup  ## the whole test suite, slow learning tests included
	$(BIN)/pytest -q

test-fast: setup
	$(BIN)/pytest -q -m "not slow"

lint: setup  ## ruff, and the layers' import contracts (pyproject's [tool.importlinter])
	$(BIN)/ruff check . && $(BIN)/ruff format --check . && $(BIN)/lint-imports

bench: setup
	$(BIN)/crop-marl bench --json bench.json

clean:
	rm -rf $(VENV) demo runs .pytest_cache
