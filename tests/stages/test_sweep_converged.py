"""Converged cells (issue 15, item 2): ``[train] stop_at_threshold`` trains until a quick evaluation
reaches the success threshold or the iteration budget runs out and records which; a sweep flags
the cells that did not converge and leaves them out of every comparison between levels."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pandas as pd
import pytest

from pipeline import metrics
from pipeline.artifacts import CellRecord, SweepSummary, TrainSummary
from pipeline.config import ConfigError, SweepConfig, load_config
from pipeline.stages import train as train_stage
from pipeline.stages.sweep import Cell, sweep
from pipeline.stages.sweep_analysis import analyse
from tests.support import CONFIGS, cell_episodes, tiny, train_record

TARGET = "proxy-moderate"


def _stopping(iterations: int, eval_interval: int):
    """The tiny cart-pole config, trained with stop_at_threshold: ``iterations`` is the budget."""
    config = tiny(iterations=iterations)
    train = dataclasses.replace(config.train, eval_interval=eval_interval, stop_at_threshold=True)
    return dataclasses.replace(config, train=train)


def _passing_from(call: int, monkeypatch, levels=None):
    """Quick evaluations (QUICK_EVAL_EPISODES episodes) run for real, but report full success from
    the ``call``-th one on (for the configs whose randomisation is in ``levels``, when given); the
    final evaluation is untouched. Returns the quick evaluations' call count."""
    real = train_stage.evaluate_in_training_domain
    calls = []

    def evaluate(config, policy, episodes):
        result = real(config, policy, episodes)
        if episodes != train_stage.QUICK_EVAL_EPISODES:
            return result
        calls.append(config.randomization)
        if len(calls) >= call and (levels is None or config.randomization in levels):
            return {**result, "success_rate": 1.0}
        return result

    monkeypatch.setattr(train_stage, "evaluate_in_training_domain", evaluate)
    return calls


def test_training_stops_at_the_first_quick_evaluation_that_reaches_the_threshold(tmp_path, monkeypatch):
    """Budget 10, a quick evaluation every 2 iterations, the second one passes: 4 iterations run,
    and the summary says so (HEAD: no such option; it trained all 10)."""
    calls = _passing_from(2, monkeypatch)
    summary = train_stage.train(_stopping(10, 2), tmp_path / "p", progress=False)
    assert len(calls) == 2
    assert summary["iterations"] == 4 and summary["iteration_budget"] == 10 and summary["converged"] is True
    log = pd.read_parquet(tmp_path / "p" / "train_log.parquet")
    assert log["iteration"].tolist() == [0, 1, 2, 3]
    assert log["eval_success_rate"].notna().tolist() == [False, True, False, True]
    assert summary["env_steps"] == 4 * 32 * 8
    assert summary["time_to_threshold_s"] == pytest.approx(log["wall_time_s"].iloc[-1])
    assert TrainSummary.from_dict(json.loads((tmp_path / "p" / "summary.json").read_text())).converged is True


def test_training_that_never_reaches_the_threshold_runs_its_budget_and_says_so(tmp_path):
    """A real short cart-pole run (90 % is out of reach in 3 tiny iterations): the whole budget, an
    extra quick evaluation at its last iteration (off the 2-iteration grid), converged false."""
    summary = train_stage.train(_stopping(3, 2), tmp_path / "p", progress=False)
    assert summary["iterations"] == 3 and summary["iteration_budget"] == 3 and summary["converged"] is False
    assert summary["time_to_threshold_s"] is None
    log = pd.read_parquet(tmp_path / "p" / "train_log.parquet")
    assert log["eval_success_rate"].notna().tolist() == [False, True, True]
    assert (log["eval_success_rate"].dropna() < 0.9).all()


def test_stop_at_threshold_is_loaded_strictly(tmp_path):
    base = (CONFIGS / "cartpole.toml").read_text().replace("stop_at_threshold = true\n", "")
    path = tmp_path / "c.toml"
    path.write_text(base.replace("eval_interval = 10", "eval_interval = 0\nstop_at_threshold = true"))
    with pytest.raises(ConfigError, match=r"train\.stop_at_threshold: needs train\.eval_interval > 0"):
        load_config(path)
    path.write_text(base.replace("eval_interval = 10", "eval_interval = 10\nstop_at_threshold = 1"))
    with pytest.raises(ConfigError, match=r"train\.stop_at_threshold: expected true or false"):
        load_config(path)
    path.write_text(base.replace("eval_interval = 10", "eval_interval = 10\nstop_at_threshold = true"))
    assert load_config(path).train.stop_at_threshold is True
    path.write_text(base)
    assert load_config(path).train.stop_at_threshold is False  # the default trains every iteration, as before
    assert load_config(CONFIGS / "cartpole.toml").train.stop_at_threshold is True  # the shipped recipe converges


def _table(rng, levels=("none", "low", "medium"), seeds=(1, 2, 3), episodes=30) -> pd.DataFrame:
    """Every cell on the same episodes (a shared start effect); medium-seed2 scores far higher in
    the target than any other cell, so that it alone would make medium the best level."""
    start = rng.uniform(0.2, 0.6, episodes)
    base = {"none": 0.30, "low": 0.45, "medium": 0.40}
    frames = []
    for level in levels:
        for seed in seeds:
            cell = f"{level}-seed{seed}"
            source = np.clip(start + 0.3 + rng.normal(0, 0.02, episodes), 0, 1)
            target = start + base[level] - 0.3 + rng.normal(0, 0.03, episodes) + (0.6 if cell == "medium-seed2" else 0)
            for domain, scores in (("mujoco", source), (TARGET, target)):
                frames.append(cell_episodes(domain, scores, cell, level, seed))
    return pd.concat(frames, ignore_index=True)


def test_an_unconverged_cell_is_flagged_and_left_out_of_every_comparison_between_levels():
    """medium-seed2 did not converge: listed in ``unconverged``, absent from medium's gap, score and
    the recommendation (with it, medium would win), kept in the correlations; a cell trained
    without stop_at_threshold (no ``converged`` recorded) is never left out."""
    table = _table(np.random.default_rng(3))
    cells = [Cell(level, seed) for level in ("none", "low", "medium") for seed in (1, 2, 3)]
    records = [
        CellRecord.from_dict(
            {
                "cell": c.name,
                "level": c.level,
                "seed": c.seed,
                "status": "ok",
                "train": train_record(False if c.name == "medium-seed2" else (None if c.seed == 3 else True)),
            }
        )
        for c in cells
    ]
    out = analyse(table, cells, records=records)
    assert out["unconverged"] == ["medium-seed2"]
    kept = table[table["cell"] != "medium-seed2"]
    wide = {
        d: g.pivot(index="seed", columns="episode", values="normalised_score")
        for d, g in kept[kept["level"] == "medium"].groupby("domain")
    }
    expected = metrics.crossed_gap(wide["mujoco"].to_numpy(), wide[TARGET].to_numpy())
    assert out["levels"]["medium"][TARGET]["gap"] == pytest.approx(expected.as_dict())
    assert out["levels"]["medium"][TARGET]["seeds"] == 2 and out["levels"]["low"][TARGET]["seeds"] == 3
    answer = out["answer"][TARGET]
    assert answer["levels"]["medium"]["policies"] == 2
    assert answer["levels"]["medium"]["score"]["value"] == pytest.approx(wide[TARGET].to_numpy().mean())
    assert answer["recommended"] == "low" and answer["runner_up"] == "medium" and answer["paired_policies"] == 2
    with_it = analyse(table, cells)  # no records: nothing is known to be unconverged
    assert with_it["answer"][TARGET]["recommended"] == "medium" and with_it["unconverged"] == []
    assert out["correlation"][TARGET]["policies"] == 9
    summary = SweepSummary.from_dict({"experiment": "x", "cells": [r.to_dict() for r in records], **out})
    assert summary.unconverged == ("medium-seed2",)


def test_a_sweep_records_each_cells_iterations_and_flags_the_unconverged_one(tmp_path, monkeypatch, capsys):
    """A tiny real sweep with stop_at_threshold and a budget of 2: the `none` cell's quick evaluation
    passes at iteration 1, the `low` cell's never does. Each cell.json records the iterations used
    and ``converged``; the summary lists the unconverged cell, and the CLI prints it."""
    from pipeline.cli import main
    from randomization import PRESETS

    _passing_from(1, monkeypatch, levels=[PRESETS["none"]])
    config = _stopping(50, 1)
    config = dataclasses.replace(
        config,
        sweep=SweepConfig(
            levels=["none", "low"], seeds=[1], iterations=2, episodes=3, robustness_episodes=0, targets=["proxy-mild"]
        ),
    )
    summary = sweep(config, tmp_path / "run", executor="process", workers=1, progress=False)
    trains = {c["cell"]: c["train"] for c in summary["cells"]}
    assert trains["none-seed1"]["iterations"] == 1 and trains["none-seed1"]["converged"] is True
    assert trains["low-seed1"]["iterations"] == 2 and trains["low-seed1"]["converged"] is False
    assert all(t["iteration_budget"] == 2 for t in trains.values())
    assert summary["unconverged"] == ["low-seed1"]
    assert summary["levels"]["low"] == {} and set(summary["levels"]["none"]) == {"proxy-mild"}
    assert summary["answer"]["proxy-mild"]["recommended"] == "none"
    assert summary["answer"]["proxy-mild"]["runner_up"] is None  # the only level left to compare
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["unconverged"] == ["low-seed1"]

    import pipeline.stages.sweep as sweep_module

    monkeypatch.setattr(sweep_module, "sweep", lambda *args, **kwargs: summary)
    assert main(["sweep", "--config", str(CONFIGS / "cartpole.toml"), "--out", str(tmp_path / "cli")]) == 0
    printed = capsys.readouterr().out
    assert "answer: proxy-mild: none is the only level with converged cells: nothing to compare" in printed
    assert "1 cell(s) did not reach the success threshold within their budget" in printed
    assert "low-seed1" in printed
