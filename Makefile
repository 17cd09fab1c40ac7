# Set-up and the two commands of the README. The venv gets PyTorch's CPU build (no multi-GB CUDA
# libraries) from PyTorch's CPU wheel index; where that index cannot be reached, the plain pins
# instead (on this project's machines a local wheel directory provides the CPU build). Then the
# package with every extra: training, Ray, pygame, video, the consumer examples, dev tools, docs.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
TORCH_INDEX ?= https://download.pytorch.org/whl/cpu
TORCH ?= torch==2.13.0
# BenchMARL needs torchvision; the release built for the torch above, or pip replaces torch
TORCHVISION ?= torchvision==0.28.0
EXTRAS ?= all,dev,docs

.PHONY: setup torch demo test test-fast lint docs dist bench clean

$(BIN)/.torch:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	@if $(BIN)/python -c "import sys, urllib.request; urllib.request.urlopen(sys.argv[1], timeout=15)" \
			"$(TORCH_INDEX)/torch/" 2>/dev/null; then \
		echo "torch: the CPU build from $(TORCH_INDEX)"; \
		$(BIN)/pip install --quiet --index-url "$(TORCH_INDEX)" "$(TORCH)" "$(TORCHVISION)"; \
	else \
		echo "torch: $(TORCH_INDEX) unreachable, installing the plain pins $(TORCH) $(TORCHVISION)"; \
		$(BIN)/pip install --quiet "$(TORCH)" "$(TORCHVISION)"; \
	fi
	touch $@

$(BIN)/.installed: pyproject.toml $(BIN)/.torch
	$(BIN)/pip install --quiet -e ".[$(EXTRAS)]"
	touch $@

torch: $(BIN)/.torch  ## only the venv and the CPU torch

setup: $(BIN)/.installed

demo: setup  ## the main job: Radius CROP vs Full Observation on HoleyGrid -> HoleyGridShift
	$(BIN)/crop-marl demo --out demo

test: setup  ## the whole test suite, slow learning tests and the consumer examples included
	$(BIN)/pytest -q

test-fast: setup
	$(BIN)/pytest -q -m "not slow"

lint: setup  ## ruff, the layers' import contracts (pyproject's [tool.importlinter]), mypy (env layer)
	$(BIN)/ruff check . && $(BIN)/ruff format --check . && $(BIN)/lint-imports && $(BIN)/mypy

docs: setup  ## the documentation site into site/ (Sphinx + Furo; every warning is an error)
	rm -rf site
	$(BIN)/python -m sphinx -W --keep-going -q -b html -d build/doctrees docs site
	@echo "open site/index.html"

dist: setup  ## sdist and wheel into dist/, checked by twine
	rm -rf dist
	$(BIN)/python -m build --outdir dist .
	$(BIN)/twine check --strict dist/*

bench: setup
	$(BIN)/crop-marl bench --json bench.json

clean:
	rm -rf $(VENV) demo runs .pytest_cache site dist build
