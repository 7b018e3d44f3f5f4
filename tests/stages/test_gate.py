"""The regress stage (``regress`` / ``baseline``, and their commands) on real evaluate outputs of a
real (tiny) policy: the gate passes on noise, fails on a stricter baseline, and a user's mistake is
one line and exit code 2. The comparison itself is tested in tests/analysis/test_gate.py."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from pipeline.artifacts import SCHEMA_VERSION_KEY, Baseline, read_baseline, read_evaluation_summary
from pipeline.cli import main
from pipeline.stages.evaluate import evaluate
from pipeline.stages.regress import baseline, regress


def _edit(path: Path, change) -> None:
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))


def learned(eval_dir: Path, out: Path) -> Path:
    """A copy of ``eval_dir`` as if its policy had learned the task: source success 100 %. The
    fixture policy (2 PPO iterations) succeeds in no episode; `baseline` refuses a policy below its
    train.success_threshold, and a baseline whose source success is 0 fails every gate."""
    shutil.copytree(eval_dir, out)
    _edit(out / "summary.json", lambda d: d["source"].update(success={"value": 1.0, "ci_low": 0.9, "ci_high": 1.0}))
    return out


@pytest.fixture
def eval_dir(evaluated, tmp_path) -> Path:
    return learned(evaluated[0], tmp_path / "learned")


def _stricter(baseline_path: Path) -> None:
    """A baseline stricter than reality: every target scored 0.2 above the source on every episode."""
    data = json.loads(baseline_path.read_text())
    for target in data["targets"].values():
        target["scores"] = [s + 0.2 for s in data["source"]["scores"]]
        target["gap"] = {"value": -0.2, "ci_low": -0.2, "ci_high": -0.2}
    baseline_path.write_text(json.dumps(data))


def test_cli_gate_passes_on_noise_and_fails_on_a_stricter_baseline(eval_dir, evaluated, policy_dir, tmp_path, capsys):
    summary = evaluated[1]
    baselines = tmp_path / "baselines"
    assert main(["baseline", "--eval", str(eval_dir), "--baselines", str(baselines)]) == 0
    path = baselines / f"{summary['experiment']}.json"
    assert "rewrote baseline" in capsys.readouterr().out and path.is_file()

    noisy = tmp_path / "seed1"
    evaluate(policy_dir, tmp_path / "seed1-raw", episodes=6, seed=1, sweeps=False, progress=False, workers=1)
    learned(tmp_path / "seed1-raw", noisy)
    md = tmp_path / "gate.md"
    assert main(["regress", "--eval", str(noisy), "--baselines", str(baselines), "--summary", str(md)]) == 0
    assert "PASSED" in md.read_text()

    _stricter(path)
    assert main(["regress", "--eval", str(eval_dir), "--baselines", str(baselines)]) == 1
    captured = capsys.readouterr()
    assert "regression gate FAILED" in captured.err and "**regressed**" in captured.out
    assert f"{summary['experiment']}: pybullet: gap grew by" in captured.err  # each failure names its target


def test_baseline_refuses_a_policy_below_its_success_threshold(evaluated, tmp_path, capsys):
    """The fixture policy succeeds in 0 % of its source episodes, below cartpole's
    train.success_threshold (90 %): HEAD wrote that baseline, whose floor of 0 can never fail."""
    eval_dir, summary = evaluated
    assert summary["source"]["success"]["value"] < 0.9
    assert main(["baseline", "--eval", str(eval_dir), "--baselines", str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    success = f"{summary['source']['success']['value']:.0%}"
    assert len(err) == 1 and err[0].startswith(f"error: {summary['experiment']}: source success {success}")
    assert "below its training threshold 90%" in err[0]
    assert not (tmp_path / "b").exists()


def test_a_new_target_fails_the_cli_gate_unless_allowed(eval_dir, tmp_path, capsys):
    """A target the baseline does not have: HEAD printed a note and passed."""
    [(path, _)] = baseline([eval_dir], tmp_path / "b")
    _edit(path, lambda d: d["targets"].pop("pybullet"))
    assert main(["regress", "--eval", str(eval_dir), "--baselines", str(tmp_path / "b")]) == 1
    captured = capsys.readouterr()
    assert "pybullet: new target with no baseline" in captured.err and "**regressed**" in captured.out
    assert main(["regress", "--eval", str(eval_dir), "--baselines", str(tmp_path / "b"), "--allow-new-targets"]) == 0
    assert "target pybullet has no baseline yet" in capsys.readouterr().out


def test_a_parity_override_fails_the_cli_gate(eval_dir, tmp_path, capsys):
    """An evaluation reported with --allow-parity-failure fails the gate against its own baseline."""
    [(path, record)] = baseline([eval_dir], tmp_path / "b")
    _edit(eval_dir / "summary.json", lambda d: d.update(parity_override=True))
    assert main(["regress", "--eval", str(eval_dir), "--baselines", str(tmp_path / "b")]) == 1
    err = capsys.readouterr().err
    assert f"{record.experiment}: backend parity failed and the gaps were reported anyway" in err


def test_cli_gate_without_a_baseline_is_exit_2(evaluated, tmp_path, capsys):
    assert main(["regress", "--eval", str(evaluated[0]), "--baselines", str(tmp_path)]) == 2
    assert "make baseline" in capsys.readouterr().err


def test_baseline_and_regress_take_explicit_paths(eval_dir, tmp_path):
    [(path, record)] = baseline([eval_dir], tmp_path / "b")
    assert path == tmp_path / "b" / f"{record.experiment}.json"
    text = path.read_text()
    data = json.loads(text)
    assert data.pop(SCHEMA_VERSION_KEY) == 1 and Baseline.from_dict(data) == record == read_baseline(path)
    assert text == json.dumps({SCHEMA_VERSION_KEY: 1, **record.to_dict()}, indent=1) + "\n"
    assert set(record.targets) == set(read_evaluation_summary(eval_dir).targets)

    summary_md = tmp_path / "out" / "summary.md"
    [result] = regress([eval_dir], tmp_path / "b", summary_path=summary_md)
    assert result.passed and all(abs(r.increase) < 1e-6 for r in result.rows)
    assert summary_md.read_text().startswith("## Transfer-gap regression gate: PASSED")


def test_a_malformed_baseline_or_summary_is_exit_2_naming_file_and_field(eval_dir, tmp_path, capsys):
    baselines = tmp_path / "baselines"
    [(path, _)] = baseline([eval_dir], baselines)
    data = json.loads(path.read_text())
    del data["source"]["scores"]
    path.write_text(json.dumps(data))
    assert main(["regress", "--eval", str(eval_dir), "--baselines", str(baselines)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"error: {path}: source.scores: missing"]

    broken = tmp_path / "eval"
    broken.mkdir()
    (broken / "summary.json").write_text((eval_dir / "summary.json").read_text()[:200])  # truncated
    assert main(["regress", "--eval", str(broken), "--baselines", str(baselines)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{broken}/summary.json: not valid JSON" in err[0]


def test_an_evaluation_without_an_experiment_name_is_refused(evaluated, tmp_path, capsys):
    eval_dir, _ = evaluated
    old = tmp_path / "old"
    old.mkdir()
    data = json.loads((eval_dir / "summary.json").read_text())
    del data["experiment"]  # evaluated before the gate existed
    (old / "summary.json").write_text(json.dumps(data))
    (old / "episodes.parquet").write_bytes((eval_dir / "episodes.parquet").read_bytes())
    assert main(["regress", "--eval", str(old), "--baselines", str(tmp_path)]) == 2
    assert "no experiment name" in capsys.readouterr().err
