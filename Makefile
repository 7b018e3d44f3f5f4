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

.PHONY: help venv test lint format parity train sweep evaluate pipeline clean bench-train bench-eval

help: ## list the targets
	@grep -E '^[a-zA-Z_-]+:.*## ' $(MAKEFILE_LIST) | awk -F':.*## ' '{printf "  make %-12s %s\n", $$1, $$2}'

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

$(RUNS)/parity/%.json: $(STAMP) robots/%/robot.toml $(wildcard robots/*/*.urdf)
	@mkdir -p $(dir $@)
	$(PY) -m pipeline parity --robot $* --json $@

parity: $(foreach r,$(ROBOTS),$(RUNS)/parity/$(r).json) ## backend parity for every shipped robot (runs/parity/*.json)

# Stages over files, for EXP=<experiment> (pipeline/configs/$(EXP).toml). Each stage writes its
# folder atomically; the summary.json inside is the make target.
EXP ?= cartpole
EXECUTOR ?= process
RUN := $(RUNS)/$(EXP)

$(RUN)/policy/summary.json: $(STAMP) pipeline/configs/$(EXP).toml
	rm -rf $(RUN)/policy
	$(PY) -m pipeline train --config pipeline/configs/$(EXP).toml --out $(RUN)/policy

$(RUN)/eval/summary.json: $(RUN)/policy/summary.json
	rm -rf $(RUN)/eval
	$(PY) -m pipeline evaluate --policy $(RUN)/policy --out $(RUN)/eval

$(RUN)/sweep/summary.json: $(STAMP) pipeline/configs/$(EXP).toml
	$(PY) -m pipeline sweep --config pipeline/configs/$(EXP).toml --out $(RUN)/sweep --executor $(EXECUTOR)

train: $(RUN)/policy/summary.json ## train EXP (default cartpole) into runs/EXP/policy
sweep: $(RUN)/sweep/summary.json ## DR levels x seeds for EXP into runs/EXP/sweep (resumable; EXECUTOR=ray for Ray)
evaluate: $(RUN)/eval/summary.json ## evaluate EXP's policy in every target into runs/EXP/eval

# The pipeline grows with its stages: parity, train, evaluate today (sweep and report to come).
pipeline: parity evaluate ## run the default experiment end to end
	@echo "pipeline done: parity in $(RUNS)/parity/, policy in $(RUN)/policy/, evaluation in $(RUN)/eval/summary.json"

bench-eval: $(RUNS)/cartpole/policy/summary.json ## benchmark: 100 paired cartpole episodes, proxy vs bare Pinocchio
	$(PY) -m pipeline.bench eval --policy $(RUNS)/cartpole/policy

clean: ## remove run artifacts (keeps .venv)
	rm -rf $(RUNS)

bench-train: $(STAMP) ## benchmark: raw mujoco.batch vs env stepping, time to success per task
	$(PY) -m pipeline.bench train --json $(RUNS)/bench/train.json
