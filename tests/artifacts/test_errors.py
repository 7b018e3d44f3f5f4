"""Reading a malformed, truncated or newer file is one ArtifactError naming the file and the field,
never a KeyError traceback; the schema version is written first, missing means 1, newer is refused."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest

from pipeline import artifacts
from pipeline.artifacts import SCHEMA_VERSION_KEY, ArtifactError, TrainConfig
from pipeline.cli import main
from pipeline.gate import make_baseline
from tests.support import REPO

BASELINE = REPO / "reports" / "baselines" / "cartpole-regress.json"


@pytest.fixture
def eval_copy(evaluated, tmp_path) -> Path:
    out = tmp_path / "runs" / "x" / "eval"
    shutil.copytree(evaluated[0], out)
    return out


def _edit(path: Path, change) -> None:
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))


@pytest.mark.parametrize(
    ("change", "field", "problem"),
    [
        (lambda d: d["targets"]["pybullet"].pop("gap"), "targets.pybullet.gap", "missing"),
        (lambda d: d["targets"]["pybullet"]["gap"].pop("ci_low"), "targets.pybullet.gap.ci_low", "missing"),
        (lambda d: d.update(episodes="six"), "episodes", "expected an integer, got 'six'"),
        (lambda d: d.update(episodes=True), "episodes", "expected an integer, got true"),
        (lambda d: d["source"].update(colour="red"), "source.colour", "unknown key"),
        (lambda d: d["robustness"].update(mass=[]), "robustness.mass", "expected an object, got a list"),
        (lambda d: d.update(targets=None), "targets", "expected an object, got null"),
    ],
)
def test_a_malformed_summary_names_the_file_and_the_field(eval_copy, change, field, problem):
    path = eval_copy / "summary.json"
    _edit(path, change)
    with pytest.raises(ArtifactError) as exc:
        artifacts.read_evaluation_summary(eval_copy)
    assert str(exc.value) == f"{path}: {field}: {problem}"


def test_relative_paths_are_named_as_given(eval_copy, monkeypatch):
    _edit(eval_copy / "summary.json", lambda d: d["targets"]["pybullet"].pop("gap"))
    monkeypatch.chdir(eval_copy.parents[2])
    with pytest.raises(ArtifactError, match=r"^runs/x/eval/summary.json: targets.pybullet.gap: missing$"):
        artifacts.read_evaluation_summary(Path("runs/x/eval"))


@pytest.mark.parametrize("name", ["summary.json", "parity.json"])
def test_a_truncated_json_file_is_an_artifact_error(eval_copy, name):
    path = eval_copy / name
    path.write_text(path.read_text()[: len(path.read_text()) // 2])
    reader = artifacts.read_evaluation_summary if name == "summary.json" else artifacts.read_parity
    with pytest.raises(ArtifactError, match=rf"^{path}: not valid JSON \("):
        reader(eval_copy)


@pytest.mark.parametrize("name", ["episodes.parquet", "trajectories.parquet"])
def test_a_truncated_parquet_file_is_an_artifact_error(eval_copy, name):
    path = eval_copy / name
    path.write_bytes(path.read_bytes()[:100])
    reader = artifacts.read_episodes if name == "episodes.parquet" else artifacts.read_trajectories
    with pytest.raises(ArtifactError, match=rf"^{path}: unreadable Parquet"):
        reader(eval_copy)


def test_a_table_without_a_column_names_it(eval_copy):
    import pandas as pd

    path = eval_copy / "episodes.parquet"
    pd.read_parquet(path).drop(columns=["normalised_score", "success"]).to_parquet(path)
    with pytest.raises(ArtifactError, match=rf"^{path}: column normalised_score, success: missing$"):
        artifacts.read_episodes(eval_copy)


def test_missing_files(eval_copy):
    (eval_copy / "parity.json").unlink()
    (eval_copy / "trajectories.parquet").unlink()
    assert artifacts.read_parity(eval_copy, required=False) is None
    assert artifacts.read_trajectories(eval_copy, required=False) is None
    with pytest.raises(ArtifactError, match=rf"^{eval_copy / 'parity.json'}: missing$"):
        artifacts.read_parity(eval_copy)


LATER_CURVE_KEYS = ("ci_low", "ci_high", "breaking_point_ci")


def _as_old(data: dict) -> None:
    """A summary as written before the report stage (no experiment name, no parity verdict) and
    before issue 12 (no parity override, no omitted sweeps, robustness curves without intervals)."""
    for name in ("experiment", "parity_passed", "parity_override", "robustness_omitted"):
        data.pop(name, None)
    for curve in data["robustness"].values():
        for name in LATER_CURVE_KEYS:
            curve.pop(name, None)


def test_an_old_summary_without_the_later_keys_still_reads(eval_copy):
    _edit(eval_copy / "summary.json", _as_old)
    summary = artifacts.read_evaluation_summary(eval_copy)
    assert summary.experiment is None and summary.parity_passed is None and summary.name == summary.task
    assert "experiment" not in summary.to_dict() and "parity_passed" not in summary.to_dict()
    # absent means false and none
    assert summary.parity_overridden is False and summary.omitted_sweeps == {}
    assert "parity_override" not in summary.to_dict() and "robustness_omitted" not in summary.to_dict()
    assert summary.robustness, "the fixture evaluation has robustness sweeps"
    for curve in summary.robustness.values():
        assert curve.ci_low is None and curve.breaking_point_ci is None
        assert not set(LATER_CURVE_KEYS) & set(curve.to_dict())


@pytest.mark.parametrize(
    ("change", "field", "problem"),
    [
        (lambda d: d.update(parity_override="yes"), "parity_override", "expected true or false, got 'yes'"),
        (
            lambda d: d.update(robustness_omitted={"pd_gain_error": 3}),
            "robustness_omitted.pd_gain_error",
            "expected a string, got 3",
        ),
        (
            lambda d: next(iter(d["robustness"].values())).update(breaking_point_ci={"low": 0.1, "high": None}),
            "breaking_point_ci.no_break_fraction",
            "missing",
        ),
    ],
)
def test_the_issue_12_keys_are_read_strictly(eval_copy, change, field, problem):
    """The new keys are typed like the old ones: a wrong value names the file and the field."""
    path = eval_copy / "summary.json"
    _edit(path, change)
    with pytest.raises(ArtifactError) as exc:
        artifacts.read_evaluation_summary(eval_copy)
    assert str(exc.value).startswith(f"{path}: ") and str(exc.value).endswith(f"{field}: {problem}")


VERSIONED = [
    (artifacts.EvaluationSummary, "evaluated"),
    (artifacts.TrainSummary, "policy"),
    (artifacts.Baseline, "baseline"),
]


def _versioned_file(kind: str, evaluated, policy_dir) -> Path:
    return {
        "evaluated": evaluated[0] / "summary.json",
        "policy": policy_dir / "summary.json",
        "baseline": BASELINE,
    }[kind]


@pytest.mark.parametrize(("cls", "kind"), VERSIONED, ids=[c.__name__ for c, _ in VERSIONED])
def test_schema_version(cls, kind, evaluated, policy_dir, tmp_path):
    data = json.loads(_versioned_file(kind, evaluated, policy_dir).read_text())
    data.pop(SCHEMA_VERSION_KEY, None)
    record = cls.from_dict(data)  # missing: version 1
    path = tmp_path / "out.json"
    artifacts.core.write_record(path, record)
    written = json.loads(path.read_text())
    assert next(iter(written)) == SCHEMA_VERSION_KEY and written[SCHEMA_VERSION_KEY] == cls.SCHEMA_VERSION == 1
    assert cls.from_dict(written, path) == record
    for bad, problem in (
        (2, "version 2 is newer than this pipeline reads (up to 1)"),
        ("1", "expected a positive integer"),
    ):
        with pytest.raises(ArtifactError, match="^" + re.escape(f"{path}: schema_version: {problem}")):
            cls.from_dict({**data, SCHEMA_VERSION_KEY: bad}, path)


def test_a_newer_committed_baseline_is_refused_by_the_gate(evaluated, tmp_path, capsys):
    baselines = tmp_path / "baselines"
    # written directly: `baseline` refuses the fixture policy, which succeeds in no source episode
    record = make_baseline(artifacts.read_evaluation_summary(evaluated[0]), artifacts.read_episodes(evaluated[0]))
    path = artifacts.baseline_path(baselines, record.experiment)
    artifacts.write_baseline(path, record)
    _edit(path, lambda d: d.update({SCHEMA_VERSION_KEY: 7}))
    assert main(["regress", "--eval", str(evaluated[0]), "--baselines", str(baselines)]) == 2
    assert f"{path}: schema_version: version 7 is newer" in capsys.readouterr().err


def test_the_training_config_in_either_form(policy_dir, tmp_path):
    """config.json stored {"preset", "ranges"}, and stores the resolved ranges from now on: both read,
    the section comes back raw (the caller builds the DR object)."""
    data = json.loads((policy_dir / "config.json").read_text())
    forms = (
        {"preset": "low", "ranges": {"link_mass_scale": [0.8, 1.2]}},
        {"link_mass_scale": [0.9, 1.1], "action_latency_steps": [0.0, 2.0]},
        data["randomization"],  # whichever the train stage writes today
    )
    for randomization in forms:
        stored = {**data, "randomization": randomization}
        (tmp_path / "config.json").write_text(json.dumps(stored))
        config = artifacts.read_train_config(tmp_path)
        assert config.randomization == randomization and config.experiment_name == data["experiment"]["name"]
        assert config.to_dict() == stored and TrainConfig.from_dict(config.to_dict()) == config
    for randomization, field, problem in (
        ({"link_mass_scale": [0.9]}, "randomization.link_mass_scale", "expected [low, high], got a list of 1"),
        ({"link_mass_scale": ["a", 1]}, "randomization.link_mass_scale[0]", "expected a number, got 'a'"),
        ({"preset": 3, "ranges": {}}, "randomization.preset", "expected a string, got 3"),
        ({"preset": "low", "extra": 1}, "randomization.extra", "unknown key"),
    ):
        (tmp_path / "config.json").write_text(json.dumps({**data, "randomization": randomization}))
        with pytest.raises(
            ArtifactError, match="^" + re.escape(f"{tmp_path / 'config.json'}: {field}: {problem}") + "$"
        ):
            artifacts.read_train_config(tmp_path)
    (tmp_path / "config.json").write_text(json.dumps({k: v for k, v in data.items() if k != "experiment"}))
    with pytest.raises(ArtifactError, match=r"config.json: experiment: missing$"):
        artifacts.read_train_config(tmp_path)
    (tmp_path / "config.json").unlink()
    assert artifacts.read_train_config(tmp_path, required=False) is None


def test_a_report_of_a_malformed_output_is_exit_2_naming_the_field(eval_copy, tmp_path, capsys):
    _edit(eval_copy / "summary.json", lambda d: d["targets"]["pybullet"].pop("gap"))
    assert main(["report", "--in", str(eval_copy), "--out", str(tmp_path / "r"), "--no-recording"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"error: {eval_copy / 'summary.json'}: targets.pybullet.gap: missing"]
    assert not (tmp_path / "r").exists()
