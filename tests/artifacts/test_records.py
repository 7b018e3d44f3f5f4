"""The files layer on real outputs: every record round-trips exactly (from_dict(to_dict(x)) == x and
to_dict(from_dict(d)) == d), the writers write what the stages wrote before them (plus the schema
version), the readers check the Parquet columns, and the committed baselines still load."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest

from pipeline import artifacts
from pipeline.artifacts import (
    SCHEMA_VERSION_KEY,
    Baseline,
    CellRecord,
    EvaluationSummary,
    ParityRecord,
    SweepSummary,
    TrainConfig,
    TrainSummary,
)
from tests.support import REPO

BASELINES = sorted((REPO / "reports" / "baselines").glob("*.json"))


def _stage_json(path: Path) -> dict:
    """A file's JSON as the stage meant it: the schema version (written from now on) set aside."""
    data = json.loads(path.read_text())
    assert data.pop(SCHEMA_VERSION_KEY, 1) == 1
    return data


def assert_round_trip(cls, data: dict, where="<dict>"):
    record = cls.from_dict(data, where)
    assert json.dumps(record.to_dict()) == json.dumps(data)  # same keys, order, nesting and values
    assert record.to_dict() == data
    assert cls.from_dict(record.to_dict()) == record
    return record


def test_train_records_round_trip(policy_dir):
    summary = assert_round_trip(TrainSummary, _stage_json(policy_dir / "summary.json"))
    assert summary == artifacts.read_train_summary(policy_dir)
    config = assert_round_trip(TrainConfig, json.loads((policy_dir / "config.json").read_text()))
    assert config.experiment_name == "cartpole" and isinstance(config.randomization, dict)
    log = artifacts.read_train_log(policy_dir)
    assert list(log.columns[: len(artifacts.TRAIN_LOG_COLUMNS)]) == list(artifacts.TRAIN_LOG_COLUMNS)


def test_evaluation_records_round_trip(evaluated):
    eval_dir, returned = evaluated
    summary = assert_round_trip(EvaluationSummary, _stage_json(eval_dir / "summary.json"))
    # evaluate() returns what summary.json holds, schema version included
    assert summary.to_file_dict() == returned and summary == artifacts.read_evaluation_summary(eval_dir)
    assert returned[SCHEMA_VERSION_KEY] == EvaluationSummary.SCHEMA_VERSION
    assert EvaluationSummary.from_dict(returned) == summary  # the stage's own dict converts as it is
    assert summary.name == returned["experiment"] and set(summary.targets) == set(returned["targets"])
    parity = assert_round_trip(ParityRecord, json.loads((eval_dir / "parity.json").read_text()))
    assert parity == artifacts.read_parity(eval_dir) and parity.passed == summary.parity_passed


def test_the_issue_12_summary_keys_round_trip(evaluated):
    """parity_override, robustness_omitted and the robustness curves' intervals (written by the
    evaluate stage through metrics.robustness_curve) are record fields: they read, compare and
    write back exactly (HEAD's records refused them as unknown keys)."""
    import numpy as np

    from pipeline import metrics

    eval_dir, _ = evaluated
    data = _stage_json(eval_dir / "summary.json")
    episodes = artifacts.read_episodes(eval_dir)
    rng = np.random.default_rng(0)
    for parameter, curve in data["robustness"].items():
        rows = episodes[episodes["domain"] == f"sweep-{parameter}"]
        points = [
            rows[rows["severity"] == s].sort_values("episode")["normalised_score"].to_numpy()
            for s in curve["severities"]
        ]
        data["robustness"][parameter] = metrics.robustness_curve(curve["severities"], points, rng)
    data.pop("robustness_omitted", None)  # the record's key order: parity_override first
    data["parity_override"] = True
    data["robustness_omitted"] = {"pd_gain_error": "'cartpole' is torque-driven: PD gains do not act on it"}
    summary = assert_round_trip(EvaluationSummary, data)
    assert summary.parity_overridden and summary.omitted_sweeps == data["robustness_omitted"]
    curve = next(iter(summary.robustness.values()))
    assert len(curve.ci_low) == len(curve.severities) and curve.breaking_point_ci.no_break_fraction >= 0


def test_episode_and_trajectory_columns_are_the_stage_tables(evaluated):
    eval_dir, _ = evaluated
    episodes = artifacts.read_episodes(eval_dir)
    assert tuple(episodes.columns) == artifacts.EPISODE_COLUMNS
    trajectories = artifacts.read_trajectories(eval_dir)
    leading = len(artifacts.TRAJECTORY_COLUMNS)
    assert tuple(trajectories.columns[:leading]) == artifacts.TRAJECTORY_COLUMNS
    assert all(
        c.startswith((artifacts.JOINT_POSITION_PREFIX, artifacts.ACTION_PREFIX)) for c in trajectories.columns[leading:]
    )
    assert artifacts.joint_position_column("slider") == "q/slider" and artifacts.action_column("slider") == "a/slider"


@pytest.mark.parametrize("path", BASELINES, ids=lambda p: p.stem)
def test_committed_baselines_load_and_round_trip(path):
    baseline = assert_round_trip(Baseline, _stage_json(path), path)
    assert baseline == artifacts.read_baseline(path) and baseline.experiment == path.stem
    assert all(len(t.scores) == len(baseline.source.scores) == baseline.episodes for t in baseline.targets.values())


def _sweep_summary(evaluated, policy_dir) -> dict:
    """A sweep summary as the sweep stage writes it, over the fixture evaluation as two cells."""
    from pipeline.stages.sweep import Cell, analyse

    train = _stage_json(policy_dir / "summary.json")
    cells = [Cell("none", 1), Cell(0.5, 2)]
    episodes = artifacts.read_episodes(evaluated[0])
    episodes = episodes[episodes["parameter"] == ""]
    table = pd.concat(
        [episodes.assign(cell=c.name, level=str(c.level), train_seed=c.seed) for c in cells], ignore_index=True
    )
    table = table.drop(columns="seed").rename(columns={"train_seed": "seed"})
    records = [{"cell": c.name, "level": c.level, "seed": c.seed, "status": "ok", "train": train} for c in cells]
    records += [{"cell": "high-seed3", "level": "high", "seed": 3, "status": "failed", "error": "RuntimeError: boom"}]
    records += [{"cell": "low-seed4", "status": "missing"}]
    return {"experiment": "fixture-sweep", "cells": records, **analyse(table, cells)}, table


def test_sweep_records_round_trip_and_the_aggregate_writer(evaluated, policy_dir, tmp_path):
    data, table = _sweep_summary(evaluated, policy_dir)
    summary = assert_round_trip(SweepSummary, json.loads(json.dumps(data, default=str)))
    assert [c.ok for c in summary.cells] == [True, True, False, False] and summary.cells[1].level == 0.5
    artifacts.write_sweep_aggregate(tmp_path, summary, table)
    text = (tmp_path / "summary.json").read_text()
    assert text == json.dumps({SCHEMA_VERSION_KEY: 1, **data}, indent=2, default=str)
    assert artifacts.read_sweep_summary(tmp_path) == summary
    assert tuple(artifacts.read_sweep_episodes(tmp_path).columns) == artifacts.SWEEP_EPISODE_COLUMNS
    pd.testing.assert_frame_equal(artifacts.read_sweep_episodes(tmp_path), table)


def test_cell_records_round_trip_with_their_traceback(policy_dir, tmp_path):
    ok = {
        "cell": "low-seed1",
        "level": "low",
        "seed": 1,
        "status": "ok",
        "train": _stage_json(policy_dir / "summary.json"),
    }
    failed = {
        "cell": "1.5-seed2",
        "level": 1.5,
        "seed": 2,
        "status": "failed",
        "error": "E: x",
        "traceback": "Traceback",
    }
    for data in (ok, failed):
        record = assert_round_trip(CellRecord, data)
        artifacts.write_cell(tmp_path / record.cell, record)
        assert (tmp_path / record.cell / "cell.json").read_text() == json.dumps(data, indent=2)
        assert artifacts.read_cell(tmp_path / record.cell) == record
    assert artifacts.read_cell(tmp_path / "nowhere", required=False) is None


def test_write_evaluation_writes_what_the_evaluate_stage_wrote(evaluated, tmp_path):
    eval_dir, _ = evaluated
    summary = artifacts.read_evaluation_summary(eval_dir)
    episodes, trajectories = artifacts.read_episodes(eval_dir), artifacts.read_trajectories(eval_dir)
    parity = json.loads((eval_dir / "parity.json").read_text())
    artifacts.write_evaluation(tmp_path, summary, episodes, trajectories, parity)
    assert (tmp_path / "summary.json").read_text() == json.dumps(
        {SCHEMA_VERSION_KEY: 1, **_stage_json(eval_dir / "summary.json")}, indent=2
    )
    assert (tmp_path / "parity.json").read_text() == (eval_dir / "parity.json").read_text()
    for name in ("episodes.parquet", "trajectories.parquet"):
        reference = tmp_path / f"reference-{name}"
        pd.read_parquet(eval_dir / name).to_parquet(reference)  # what the stage's to_parquet writes
        assert (tmp_path / name).read_bytes() == reference.read_bytes()
    assert not list(tmp_path.glob(".*tmp*")), "temporary files left behind"


def test_train_writers_write_what_the_train_stage_wrote(policy_dir, tmp_path):
    summary = artifacts.read_train_summary(policy_dir)
    artifacts.write_train_summary(tmp_path, summary)
    assert json.loads((tmp_path / "summary.json").read_text()) == {SCHEMA_VERSION_KEY: 1, **summary.to_dict()}
    artifacts.write_train_config(tmp_path, json.loads((policy_dir / "config.json").read_text()))
    assert (tmp_path / "config.json").read_text() == (policy_dir / "config.json").read_text()
    artifacts.write_train_log(tmp_path, artifacts.read_train_log(policy_dir))
    pd.testing.assert_frame_equal(artifacts.read_train_log(tmp_path), artifacts.read_train_log(policy_dir))


def test_records_compare_as_the_files_they_would_write():
    """NaN equals NaN (a ratio over a zero source score), 0 differs from 0.0 (different bytes)."""
    nan = {"value": float("nan"), "ci_low": float("nan"), "ci_high": float("nan")}
    data = {"gap": nan, "seeds": 2, "target_success": {"value": 0, "ci_low": 0.0, "ci_high": 0.5}}
    assert artifacts.LevelGap.from_dict(data) == artifacts.LevelGap.from_dict(json.loads(json.dumps(data)))
    other = {**data, "target_success": {"value": 0.0, "ci_low": 0.0, "ci_high": 0.5}}
    assert artifacts.LevelGap.from_dict(data) != artifacts.LevelGap.from_dict(other)
