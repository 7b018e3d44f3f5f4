# Sim-to-real transfer evaluation pipeline. `make help` lists the targets.
SHELL := /bin/bash
.DELETE_ON_ERROR:
.DEFAULT_GOAL := help

VENV ?= .venv
PYTHON ?= python3
PY := $(VENV)/bin/python
# torch first, from the CPU wheel: rsl-rl-lib on its own would pull a multi-GB CUDA build.
TORCH_SPEC ?= torch==2.13.0
STAMP := $(VENV)/.installed
ROBOTS := cartpole acrobot panda
RUNS := runs

.PHONY: help venv test lint format parity pipeline clean bench-train

help: ## list the targets
	@grep -E '^[a-zA-Z_-]+:.*## ' $(MAKEFILE_LIST) | awk -F':.*## ' '{printf "  make %-10s %s\n", $$1, $$2}'

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q "$(TORCH_SPEC)"
	$(PY) -m pip install -q -e '.[test]'
	@touch $@

venv: $(STAMP) ## create .venv and install the project with its test extras

test: $(STAMP) ## lint, then run the test suite
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(PY) -m pytest -q

lint: $(STAMP) ## ruff lint and format check
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

format: $(STAMP) ## ruff format and autofix
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

$(RUNS)/parity/%.json: $(STAMP) robots/%/robot.toml robots/%/%.urdf
	@mkdir -p $(dir $@)
	$(PY) -m pipeline parity --robot $* --json $@

parity: $(foreach r,$(ROBOTS),$(RUNS)/parity/$(r).json) ## backend parity for every shipped robot (runs/parity/*.json)

# The pipeline grows with its stages; today it is the parity stage (see README).
pipeline: parity ## run the default experiment end to end (today: parity)
	@echo "pipeline done: parity tables in $(RUNS)/parity/"

clean: ## remove run artifacts (keeps .venv)
	rm -rf $(RUNS)

bench-train: $(STAMP) ## benchmark: raw mujoco.batch vs env stepping, time to success per task
	$(PY) -m pipeline.bench train --json $(RUNS)/bench/train.json
