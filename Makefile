# One-command set-up: `make run` starts the workbench, `make test` runs every test.
# Everything a fresh machine needs is installed here (CI runs `make test` on a fresh clone).
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: setup run test test-fast lint format bench chromium gpu-bundle clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	# torch first and pinned: an open requirement would pull a multi-GB CUDA build
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[test]'
	touch $(STAMP)

setup: $(STAMP)

run: setup
	$(BIN)/dlo workbench

# System Chromium for the headless-browser tests (never `playwright install`: it downloads)
chromium:
	@if [ ! -x /usr/bin/chromium ]; then \
	  if [ "$$(id -u)" = 0 ]; then apt-get update -qq && apt-get install -y -qq chromium chromium-driver; \
	  else echo "browser tests need Chromium: sudo apt-get install -y chromium chromium-driver"; exit 1; fi; \
	fi

# The style check (ruff, configured in pyproject.toml) runs before the tests: `make format` fixes it.
lint: setup
	$(BIN)/ruff format --check .
	$(BIN)/ruff check .

format: setup
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

test: setup chromium lint
	$(BIN)/python -m pytest -q

test-fast: setup
	$(BIN)/python -m pytest -q -m "not slow and not browser and not robot"

bench: setup
	$(BIN)/dlo bench sim

# This package's dependencies for a GPU machine with no package index (README, GPU): parts in .gpu/
gpu-bundle: setup
	$(BIN)/python -m workbench.gpu_bundle --out .gpu

clean:
	rm -rf $(VENV) *.egg-info .pytest_cache
