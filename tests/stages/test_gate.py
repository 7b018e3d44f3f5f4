"""The regress stage (``regress`` / ``baseline``, and their commands) on real evaluate outputs of a
real (tiny) policy: the gate passes on noise, fails on a stricter baseline, and a user's mistake is
one line and exit code 2. The comparison itself is tested in tests/analysis/test_gate.py."""

from __future__ import annotations

import json
from pathlib import Path

from pipeline.artifacts import SCHEMA_VERSION_KEY, Baseline, read_baseline, read_evaluation_summary
from pipeline.cli import main
from pipeline.stages.evaluate import evaluate
from pipeline.stages.regress import baseline, regress


def _stricter(baseline_path: Path) -> None:
    """A baseline stricter than reality: every target scored 0.2 above the source on every episode."""
    data = json.loads(baseline_path.read_text())
    for target in data["targets"].values():
        target["scores"] = [s + 0.2 for s in data["source"]["scores"]]
        target["gap"] = {"value": -0.2, "ci_low": -0.2, "ci_high": -0.2}
    baseline_path.write_text(json.dumps(data))


def test_cli_gate_passes_on_noise_and_fails_on_a_stricter_baseline(evaluated, policy_dir, tmp_path, capsys):
    eval_dir, summary = evaluated
    baselines = tmp_path / "baselines"
    assert main(["baseline", "--eval", str(eval_dir), "--baselines", str(baselines)]) == 0
    path = baselines / f"{summary['experiment']}.json"
    assert "rewrote baseline" in capsys.readouterr().out and path.is_file()

    noisy = tmp_path / "seed1"
    evaluate(policy_dir, noisy, episodes=6, seed=1, sweeps=False, progress=False, workers=1)
    md = tmp_path / "gate.md"
    assert main(["regress", "--eval", str(noisy), "--baselines", str(baselines), "--summary", str(md)]) == 0
    assert "PASSED" in md.read_text()

    _stricter(path)
    assert main(["regress", "--eval", str(eval_dir), "--baselines", str(baselines)]) == 1
    captured = capsys.readouterr()
    assert "regression gate FAILED" in captured.err and "**regressed**" in captured.out


def test_cli_gate_without_a_baseline_is_exit_2(evaluated, tmp_path, capsys):
    assert main(["regress", "--eval", str(evaluated[0]), "--baselines", str(tmp_path)]) == 2
    assert "make baseline" in capsys.readouterr().err


def test_baseline_and_regress_take_explicit_paths(evaluated, tmp_path):
    eval_dir, _ = evaluated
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


def test_a_malformed_baseline_or_summary_is_exit_2_naming_file_and_field(evaluated, tmp_path, capsys):
    eval_dir, summary = evaluated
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
