"""The regression gate: it fails on a grown gap or a fallen source success, and not on noise."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pipeline import metrics
from pipeline.cli import main
from pipeline.stages.evaluate import evaluate
from reports.gate import DELTA, GateError, compare, format_markdown, make_baseline

EPISODES = 60


def write_eval(out: Path, source: np.ndarray, targets: dict[str, np.ndarray], seed: int = 0, threshold=0.5) -> Path:
    """A minimal evaluate output (summary.json + episodes.parquet) from per-episode scores."""
    out.mkdir(parents=True)
    rng = np.random.default_rng(seed)
    rows, summary_targets = [], {}
    for domain, scores in {"mujoco": source, **targets}.items():
        rows.append(
            pd.DataFrame(
                {
                    "domain": domain,
                    "episode": np.arange(len(scores)),
                    "normalised_score": scores,
                    "success": scores > threshold,
                }
            )
        )
        if domain != "mujoco":
            summary_targets[domain] = {
                "gap": metrics.transfer_gap(source, scores, rng).as_dict(),
                "success": {"value": float(np.mean(scores > threshold))},
            }
    summary = {
        "experiment": "synthetic",
        "robot": "cartpole",
        "task": "cartpole_swingup",
        "seed": seed,
        "episodes": len(source),
        "source": {"success": {"value": float(np.mean(source > threshold))}},
        "targets": summary_targets,
    }
    (out / "summary.json").write_text(json.dumps(summary))
    pd.concat(rows, ignore_index=True).to_parquet(out / "episodes.parquet")
    return out


def draw(seed: int, target_loss: float = 0.1, source_mean: float = 0.8):
    """Episode scores: the target loses ``target_loss`` on average, with episode-to-episode spread."""
    rng = np.random.default_rng(seed)
    source = np.clip(rng.normal(source_mean, 0.1, EPISODES), 0, 1)
    return source, {"proxy-mild": np.clip(source - rng.normal(target_loss, 0.08, EPISODES), 0, 1)}


@pytest.fixture
def baseline(tmp_path):
    return make_baseline(write_eval(tmp_path / "base", *draw(0)))


def test_the_same_evaluation_passes(baseline, tmp_path):
    result = compare(baseline, write_eval(tmp_path / "now", *draw(0)))
    assert result.passed and result.rows[0].increase == pytest.approx(0.0, abs=1e-6)


def test_noise_alone_does_not_fail(baseline, tmp_path):
    """Different episodes from the same distributions (another evaluation seed): never a regression."""
    for seed in range(1, 11):
        result = compare(baseline, write_eval(tmp_path / f"now{seed}", *draw(seed), seed=seed))
        assert result.passed, format_markdown([result])
        assert any("unpaired" in note for note in result.notes)


def test_a_weakened_policy_fails_on_its_gap(baseline, tmp_path):
    result = compare(baseline, write_eval(tmp_path / "now", *draw(0, target_loss=0.25)))
    assert not result.passed
    row = result.rows[0]
    assert row.regressed and row.increase > DELTA and row.lower_bound > 0
    assert "REGRESSED" in format_markdown([result]) and "proxy-mild" in format_markdown([result])


def test_a_growth_within_the_margin_passes_even_when_significant(baseline, tmp_path):
    source, targets = draw(0)
    targets = {"proxy-mild": targets["proxy-mild"] - 0.03}  # real but below delta = 0.05
    result = compare(baseline, write_eval(tmp_path / "now", source, targets))
    assert result.passed and result.rows[0].lower_bound > 0


def test_source_success_below_its_floor_fails(baseline, tmp_path):
    result = compare(baseline, write_eval(tmp_path / "now", *draw(0, source_mean=0.45)))
    assert result.source_regressed and not result.passed
    assert "below floor" in format_markdown([result])


def test_unpaired_episode_counts_are_refused(baseline, tmp_path):
    source, targets = draw(0)
    with pytest.raises(GateError, match="60"):
        compare(baseline, write_eval(tmp_path / "now", source[:30], {k: v[:30] for k, v in targets.items()}))


# With real evaluate outputs of a real (tiny) policy, through the command line.


def _stricter(baseline_path: Path) -> None:
    """A baseline stricter than reality: every target scored 0.2 above the source on every episode."""
    baseline = json.loads(baseline_path.read_text())
    for target in baseline["targets"].values():
        target["scores"] = [s + 0.2 for s in baseline["source"]["scores"]]
        target["gap"] = {"value": -0.2, "ci_low": -0.2, "ci_high": -0.2}
    baseline_path.write_text(json.dumps(baseline))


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
