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
# Fixed-base robots prove their interface with parity; legged (floating-base) ones with the contact
# conformance suite.
ROBOTS := cartpole acrobot panda
LEGGED_ROBOTS := go1
RUNS := runs

.PHONY: help venv test lint format parity conformance train sweep evaluate report calibrate pipeline view regress baseline clean bench-train bench-eval bench-sweep bench-contact bench-memory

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

parity: $(foreach r,$(ROBOTS),$(RUNS)/parity/$(r).json) ## backend parity for every shipped fixed-base robot (runs/parity/*.json)

$(RUNS)/conformance/%.json: $(STAMP) robots/%/robot.toml $(wildcard robots/*/*.urdf pipeline/sim/*.py)
	@mkdir -p $(dir $@)
	$(PY) -m pipeline conformance --robot $* --json $@

conformance: $(foreach r,$(LEGGED_ROBOTS),$(RUNS)/conformance/$(r).json) ## contact conformance for every shipped legged robot (runs/conformance/*.json)

# Stages over files, for EXP=<experiment> (pipeline/configs/$(EXP).toml): train -> sweep -> evaluate
# -> report. Each stage writes its folder atomically and the file it writes last is the make target,
# so `make` reruns a stage only when its config, its inputs or the code it runs changed.
EXP ?= cartpole
EXECUTOR ?= process
RUN := $(RUNS)/$(EXP)
CONFIG := pipeline/configs/$(EXP).toml
# What each stage's outputs depend on (the files layer and the statistics are shared by all).
FILES_CODE := $(wildcard pipeline/artifacts/*.py pipeline/metrics.py)
SIM_CODE := $(FILES_CODE) $(wildcard pipeline/sim/*.py pipeline/tasks/*.py pipeline/env.py pipeline/rollout.py robots/*.py robots/*/*.urdf robots/*/*.toml randomization/*.py pipeline/policy_io.py)
TRAIN_CODE := $(SIM_CODE) $(wildcard pipeline/train/*.py pipeline/stages/train.py pipeline/config.py)
EVAL_CODE := $(SIM_CODE) $(wildcard pipeline/stages/evaluate.py pipeline/parallel.py)
REPORT_CODE := $(wildcard reports/*.py reports/templates/* pipeline/artifacts/*.py pipeline/gate.py)

$(RUN)/policy/summary.json: $(STAMP) $(CONFIG) $(TRAIN_CODE)
	rm -rf $(RUN)/policy
	$(PY) -m pipeline train --config $(CONFIG) --out $(RUN)/policy

$(RUN)/eval/summary.json: $(RUN)/policy/summary.json $(EVAL_CODE)
	rm -rf $(RUN)/eval
	$(PY) -m pipeline evaluate --policy $(RUN)/policy --out $(RUN)/eval

# A sweep reruns only the cells whose inputs changed (each cell.json holds the content hashes of its
# resolved config and of the code it runs; pipeline/stages/sweep_cells.py), after an interruption
# or an edit alike: make only decides that the sweep must be asked.
$(RUN)/sweep/summary.json: $(STAMP) $(CONFIG) $(TRAIN_CODE) $(EVAL_CODE) $(wildcard pipeline/stages/sweep*.py)
	$(PY) -m pipeline sweep --config $(CONFIG) --out $(RUN)/sweep --executor $(EXECUTOR)

$(RUN)/report/index.html: $(RUN)/eval/summary.json $(RUN)/sweep/summary.json $(REPORT_CODE)
	$(PY) -m pipeline report --in $(RUN)/eval $(RUN)/sweep --out $(RUN)/report

train: $(RUN)/policy/summary.json ## train EXP (default cartpole) into runs/EXP/policy
sweep: $(RUN)/sweep/summary.json ## DR levels x seeds for EXP into runs/EXP/sweep (EXECUTOR=ray for Ray)
evaluate: $(RUN)/eval/summary.json ## evaluate EXP's policy in every target into runs/EXP/eval
report: $(RUN)/report/index.html ## HTML report + Rerun recording of EXP into runs/EXP/report

# Real-to-sim calibration of EXP's robot (fixed-base): record excitation logs in the proxy at
# PROFILE, calibrate MuJoCo to them, retrain EXP's config on the calibrated nominal (the config
# written beside the fit: EXP's own plus [randomization] nominal = "calibration/params.json", named
# EXP-calibrated-PROFILE), evaluate that policy, and report the evaluation with the calibration.
PROFILE ?= moderate
CALIB := $(RUNS)/calib/$(EXP)-$(PROFILE)
CALIB_ROBOT = $(shell sed -n 's/^robot *= *"\(.*\)".*/\1/p' $(CONFIG) | head -n 1)
CALIB_CODE := $(SIM_CODE) $(wildcard pipeline/calibration/*.py pipeline/stages/record.py pipeline/stages/calibrate.py)

$(CALIB)/logs/log.json: $(STAMP) $(CONFIG) $(CALIB_CODE)
	rm -rf $(CALIB)/logs
	$(PY) -m pipeline record --robot $(CALIB_ROBOT) --profile $(PROFILE) --out $(CALIB)/logs

$(CALIB)/calibration/params.json: $(CALIB)/logs/log.json
	rm -rf $(CALIB)/calibration
	$(PY) -m pipeline calibrate --robot $(CALIB_ROBOT) --logs $(CALIB)/logs --out $(CALIB)/calibration

$(CALIB)/config.toml: $(CONFIG) $(CALIB)/calibration/params.json
	awk -v suffix="-calibrated-$(PROFILE)" '/^\[/ {section = $$0} \
		section == "[experiment]" && /^name *=/ {sub(/" *$$/, suffix "\"")} {print} \
		section == "[randomization]" && /^\[randomization\]/ {print "nominal = \"calibration/params.json\""; done = 1} \
		END {if (!done) print "[randomization]\nnominal = \"calibration/params.json\""}' $(CONFIG) > $@

$(CALIB)/policy/summary.json: $(CALIB)/config.toml $(TRAIN_CODE)
	rm -rf $(CALIB)/policy
	$(PY) -m pipeline train --config $< --out $(CALIB)/policy

$(CALIB)/eval/summary.json: $(CALIB)/policy/summary.json $(EVAL_CODE)
	rm -rf $(CALIB)/eval
	$(PY) -m pipeline evaluate --policy $(CALIB)/policy --out $(CALIB)/eval

$(CALIB)/report/index.html: $(CALIB)/eval/summary.json $(REPORT_CODE)
	$(PY) -m pipeline report --in $(CALIB)/eval $(CALIB)/calibration --out $(CALIB)/report

calibrate: $(CALIB)/report/index.html ## record -> calibrate -> train on the calibrated nominal -> evaluate -> report (EXP, PROFILE; runs/calib/EXP-PROFILE)

pipeline: parity report ## run the default experiment end to end: parity, train, sweep, evaluate, report
	@echo "pipeline done. Report: $(abspath $(RUN)/report/index.html)"
	@echo "Recording: $(RUN)/report/recording.rrd (make view)"

# The viewer's servers (web viewer 9090, gRPC 9876) listen on VIEW_ADDR only: rerun's own default
# is 0.0.0.0, every interface. VIEW_ADDR=0.0.0.0 opens them to the network on purpose.
VIEW_ADDR ?= 127.0.0.1
view: $(RUN)/report/index.html ## open EXP's recording in the Rerun viewer (the bundled web viewer without a display)
	@$(if $(DISPLAY),,echo "no display: serving Rerun's web viewer at http://$(VIEW_ADDR):9090, listening on $(VIEW_ADDR) only (VIEW_ADDR=0.0.0.0 for every interface; from a remote machine forward ports 9090 and 9876, e.g. ssh -L 9090:127.0.0.1:9090 -L 9876:127.0.0.1:9876; Ctrl-C stops it)")
	$(VENV)/bin/rerun --bind $(VIEW_ADDR) $(if $(DISPLAY),,--web-viewer) $(RUN)/report/recording.rrd

# The CI regression gate: a small deterministic config per gated robot (pipeline/configs/regress/),
# trained, evaluated and compared with reports/baselines/<robot>-regress.json.
# A robot left out of REGRESS_ROBOTS is said why here ("# <robot> is not gated: ..."; tests/test_make.py).
# go1 cannot learn to walk from scratch within CI's minutes (pipeline/configs/go1.toml: 750 PPO
# iterations, about 27 min alone on 2 cores), so its regress config warm-starts from a committed
# checkpoint of an earlier, memoryless 700-iteration training (pipeline/configs/regress/go1-init.pt)
# and trains 10 iterations on.
REGRESS_ROBOTS := cartpole acrobot panda go1
REGRESS := $(RUNS)/regress
REGRESS_EVAL_ARGS := --episodes 50 --no-sweeps --seed 0
REGRESS_EVALS := $(foreach r,$(REGRESS_ROBOTS),$(REGRESS)/$(r)/eval/summary.json)
# Pattern-rule outputs are intermediate to make, which would delete them after use: keep them.
.SECONDARY: $(REGRESS_EVALS) $(foreach r,$(REGRESS_ROBOTS),$(REGRESS)/$(r)/policy/summary.json)

$(REGRESS)/%/policy/summary.json: pipeline/configs/regress/%.toml $(STAMP) $(TRAIN_CODE)
	rm -rf $(REGRESS)/$*/policy
	$(PY) -m pipeline train --config $< --out $(REGRESS)/$*/policy

$(REGRESS)/go1/policy/summary.json: pipeline/configs/regress/go1-init.pt

$(REGRESS)/%/eval/summary.json: $(REGRESS)/%/policy/summary.json $(EVAL_CODE)
	rm -rf $(REGRESS)/$*/eval
	$(PY) -m pipeline evaluate --policy $(REGRESS)/$*/policy --out $(REGRESS)/$*/eval $(REGRESS_EVAL_ARGS)

regress: $(REGRESS_EVALS) ## CI gate: fail when a transfer gap grew against reports/baselines (summary: runs/regress/summary.md)
	$(PY) -m pipeline regress --eval $(dir $(REGRESS_EVALS)) --summary $(REGRESS)/summary.md

baseline: $(REGRESS_EVALS) ## rewrite reports/baselines/*.json from the regression configs (refused below a config's success threshold; commit them)
	$(PY) -m pipeline baseline --eval $(dir $(REGRESS_EVALS))

bench-sweep: $(STAMP) ## benchmark: 1 vs 2 workers on the process pool and Ray, 4 short cart-pole cells
	$(PY) -m pipeline.bench_sweep --repeat 2 --json $(RUNS)/bench/sweep.json

bench-eval: $(RUNS)/cartpole/policy/summary.json ## benchmark: 100 paired cartpole episodes, proxy vs bare Pinocchio
	$(PY) -m pipeline.bench eval --policy $(RUNS)/cartpole/policy

clean: ## remove run artifacts (keeps .venv)
	rm -rf $(RUNS)

bench-memory: $(STAMP) ## benchmark: training and evaluation time of history and recurrent policies vs the MLP
	$(PY) -m pipeline.bench memory

bench-contact: $(STAMP) ## benchmark: Go1 contact stepping per engine vs raw mujoco.batch, 100 paired 10 s episodes per target
	$(PY) -m pipeline.bench_contact

bench-train: $(STAMP) ## benchmark: raw mujoco.batch vs env stepping, time to success per task and seed (1-10; Go1 seed 1)
	$(PY) -m pipeline.bench train --experiments cartpole acrobot panda --json $(RUNS)/bench/train.json
	$(PY) -m pipeline.bench train --experiments go1 --seeds 1 --json $(RUNS)/bench/train-go1.json
