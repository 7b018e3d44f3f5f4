"""The regression gate (pipeline.gate, pure: records in, verdict out): it fails on a grown gap or a
fallen source success, and not on noise."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pandas as pd
import pytest

from pipeline import metrics
from pipeline.artifacts import (
    Baseline,
    EvaluationSummary,
    SourceSummary,
    SuccessDrop,
    TargetSummary,
)
from pipeline.gate import BOOTSTRAP_SAMPLES, DELTA, GateError, compare, format_markdown, make_baseline

EPISODES = 60


def _target(source: np.ndarray, scores: np.ndarray, threshold: float, rng) -> TargetSummary:
    success_s, success_t = source > threshold, scores > threshold
    return TargetSummary(
        episodes=len(scores),
        gap=metrics.transfer_gap(source, scores, rng),
        mean_score=metrics.bootstrap_mean(scores, rng),
        success=metrics.wilson_interval(int(success_t.sum()), len(scores)),
        ratio=metrics.transfer_ratio(source, scores, rng),
        success_drop=SuccessDrop.from_dict(metrics.success_drop(success_s, success_t, rng)),
        diverged=0,
        terminations={"time_out": len(scores)},
    )


def evaluation(source: np.ndarray, targets: dict[str, np.ndarray], seed: int = 0, threshold=0.5, **fields):
    """(summary, episodes) of an evaluation with these per-episode scores: the gate's records
    (``fields``: more EvaluationSummary fields, e.g. parity_override)."""
    rng = np.random.default_rng(seed)
    frames = []
    for domain, scores in {"mujoco": source, **targets}.items():
        frames.append(
            pd.DataFrame(
                {
                    "domain": domain,
                    "episode": np.arange(len(scores)),
                    "normalised_score": scores,
                    "success": scores > threshold,
                }
            )
        )
    summary = EvaluationSummary(
        experiment="synthetic",
        policy="runs/synthetic/policy",
        task="cartpole_swingup",
        robot="cartpole",
        episodes=len(source),
        seed=seed,
        source=SourceSummary(
            domain="mujoco",
            mean_score=metrics.bootstrap_mean(source, rng),
            success=metrics.wilson_interval(int(np.sum(source > threshold)), len(source)),
        ),
        targets={name: _target(source, scores, threshold, rng) for name, scores in targets.items()},
        robustness={},
        replay_rms={},
        **fields,
    )
    return summary, pd.concat(frames, ignore_index=True)


def draw(seed: int, target_loss: float = 0.1, source_mean: float = 0.8):
    """Episode scores: the target loses ``target_loss`` on average, with episode-to-episode spread."""
    rng = np.random.default_rng(seed)
    source = np.clip(rng.normal(source_mean, 0.1, EPISODES), 0, 1)
    return source, {"proxy-mild": np.clip(source - rng.normal(target_loss, 0.08, EPISODES), 0, 1)}


@pytest.fixture
def baseline() -> Baseline:
    return make_baseline(*evaluation(*draw(0)))


def test_the_same_evaluation_passes(baseline):
    result = compare(baseline, *evaluation(*draw(0)))
    assert result.passed and result.rows[0].increase == pytest.approx(0.0, abs=1e-6)


def test_noise_alone_does_not_fail(baseline):
    """Different episodes from the same distributions (another evaluation seed): never a regression."""
    for seed in range(1, 11):
        result = compare(baseline, *evaluation(*draw(seed), seed=seed))
        assert result.passed, format_markdown([result])
        assert any("unpaired" in note for note in result.notes)


def test_a_weakened_policy_fails_on_its_gap(baseline):
    result = compare(baseline, *evaluation(*draw(0, target_loss=0.25)))
    assert not result.passed
    row = result.rows[0]
    assert row.regressed and row.increase > DELTA and row.lower_bound > 0
    assert "REGRESSED" in format_markdown([result]) and "proxy-mild" in format_markdown([result])


def test_a_growth_within_the_margin_passes_even_when_significant(baseline):
    source, targets = draw(0)
    targets = {"proxy-mild": targets["proxy-mild"] - 0.03}  # real but below delta = 0.05
    result = compare(baseline, *evaluation(source, targets))
    assert result.passed and result.rows[0].lower_bound > 0


def test_source_success_below_its_floor_fails(baseline):
    result = compare(baseline, *evaluation(*draw(0, source_mean=0.45)))
    assert result.source_regressed and not result.passed
    assert "below floor" in format_markdown([result])


def test_unpaired_episode_counts_are_refused(baseline):
    source, targets = draw(0)
    with pytest.raises(GateError, match="60"):
        compare(baseline, *evaluation(source[:30], {k: v[:30] for k, v in targets.items()}), origin="runs/x/eval")


def test_a_missing_target_regresses(baseline):
    source, targets = draw(0)
    result = compare(baseline, *evaluation(source, {"pybullet": targets["proxy-mild"]}), allow_new_targets=True)
    assert not result.passed and result.rows[0].reason == "proxy-mild: target missing from the evaluation"
    assert "target pybullet has no baseline yet (allowed: --allow-new-targets)" in result.notes


def test_a_new_target_fails_unless_allowed(baseline):
    """A target the baseline lacks is unchecked: HEAD only noted it and passed."""
    source, targets = draw(0)
    both = {**targets, "pybullet": targets["proxy-mild"]}
    result = compare(baseline, *evaluation(source, both))
    assert not result.passed
    [failure] = result.failures
    assert failure.startswith("synthetic: pybullet: new target with no baseline") and "--allow-new-targets" in failure
    assert compare(baseline, *evaluation(source, both), allow_new_targets=True).passed


def test_a_nan_score_fails_naming_the_target(baseline):
    """HEAD: a NaN score made the increase NaN, and NaN > delta is false: the target passed."""
    source, targets = draw(0)
    broken = targets["proxy-mild"].copy()
    broken[7] = np.nan
    result = compare(baseline, *evaluation(source, {"proxy-mild": broken}))
    assert not result.passed and result.rows[0].regressed
    assert result.rows[0].reason == "proxy-mild: 1 of 60 of its scores are NaN or infinite: the gap cannot be compared"


def test_a_nan_source_success_fails(baseline):
    """HEAD: NaN < floor is false, so a NaN source success passed."""
    summary, episodes = evaluation(*draw(0))
    nan = dataclasses.replace(summary.source, success=metrics.Estimate(math.nan, math.nan, math.nan))
    result = compare(baseline, dataclasses.replace(summary, source=nan), episodes)
    assert not result.passed and result.source_regressed
    assert "synthetic: source success is NaN: nothing to hold against the floor" in result.failures


def test_a_target_with_another_episode_count_fails_naming_it(baseline):
    """HEAD: one target episode broadcast against the baseline's 60 and was compared as if paired."""
    source, targets = draw(0)
    summary, episodes = evaluation(source, targets)
    one = episodes[(episodes["domain"] != "proxy-mild") | (episodes["episode"] == 0)]
    result = compare(baseline, summary, one)
    assert not result.passed and result.rows[0].regressed
    assert result.rows[0].reason.startswith("proxy-mild: 1 episodes, the baseline 60")


def test_a_baseline_whose_source_never_succeeded_fails(baseline):
    """A source success of 0 gives a floor of 0, which nothing falls below: HEAD's acrobot baseline
    could never fail its source. Such a baseline fails the gate, naming the experiment."""
    zero = dataclasses.replace(baseline, source=dataclasses.replace(baseline.source, success=0.0, success_floor=0.0))
    result = compare(zero, *evaluation(*draw(0)))
    assert not result.passed
    assert any(f.startswith("synthetic: the baseline's source success 0% gives a floor of 0%") for f in result.failures)


def test_an_evaluation_reported_over_a_failed_parity_check_fails(baseline):
    """parity_override (evaluate --allow-parity-failure) fails the gate, naming the experiment."""
    result = compare(baseline, *evaluation(*draw(0), parity_override=True))
    assert not result.passed and all(not r.regressed for r in result.rows)
    assert result.failures == [
        "synthetic: backend parity failed and the gaps were reported anyway (--allow-parity-failure): "
        "numbers not trustworthy"
    ]
    assert "**failed**: synthetic: backend parity failed" in format_markdown([result])
    assert compare(baseline, *evaluation(*draw(0), parity_override=False)).passed


def _standardised(rng, n: int) -> np.ndarray:
    z = rng.standard_normal(n)
    return (z - z.mean()) / z.std()


def test_the_lower_bound_decides_when_the_increase_exceeds_delta(baseline):
    """The same increase (0.08 > delta) passes when the per-episode differences are noisy (the
    one-sided bound reaches below 0) and fails when they are tight. It passes on HEAD too (the rule
    was right there); it catches a gate that decides on the increase alone."""
    assert DELTA < 0.08
    rng = np.random.default_rng(9)
    z = _standardised(rng, EPISODES)
    base_source = np.asarray(baseline.source.scores)
    base_target = np.asarray(baseline.targets["proxy-mild"].scores)
    rows = {}
    for spread in (0.5, 0.01):
        # gap_i = baseline gap_i + 0.08 + spread * z_i: mean increase exactly 0.08 either way
        target = base_target - 0.08 - spread * z
        rows[spread] = compare(baseline, *evaluation(base_source, {"proxy-mild": target})).rows[0]
    noisy, tight = rows[0.5], rows[0.01]
    assert noisy.increase == pytest.approx(0.08) and tight.increase == pytest.approx(0.08)
    assert noisy.lower_bound <= 0 and not noisy.regressed
    assert tight.lower_bound > 0 and tight.regressed


def test_the_baseline_keeps_rounded_scores_and_a_floor():
    summary, episodes = evaluation(*draw(0))
    baseline = make_baseline(summary, episodes, created_utc="2026-01-01T00:00:00Z")
    assert baseline.experiment == "synthetic" and baseline.evaluation_seed == 0 and baseline.episodes == EPISODES
    assert baseline.source.success_floor == round(max(0.0, summary.source.success.value - 0.10), 3)
    assert baseline.targets["proxy-mild"].gap == summary.targets["proxy-mild"].gap
    assert all(round(s, 6) == s for s in baseline.source.scores)
    assert Baseline.from_dict(baseline.to_dict()) == baseline


def test_the_gate_bound_is_the_shared_bootstrap_with_4000_samples(baseline):
    """The lower bound in a row is metrics.one_sided_lower_bound with the gate's sample count, drawn
    from the gate's generator (seed 0): the same numbers the gate gave before it moved."""
    summary, episodes = evaluation(*draw(0, target_loss=0.25))
    row = compare(baseline, summary, episodes).rows[0]
    scores = {d: g.sort_values("episode")["normalised_score"].to_numpy() for d, g in episodes.groupby("domain")}
    differences = (scores["mujoco"] - scores["proxy-mild"]) - (
        np.asarray(baseline.source.scores) - np.asarray(baseline.targets["proxy-mild"].scores)
    )
    bound = metrics.one_sided_lower_bound(differences, np.random.default_rng(0), samples=BOOTSTRAP_SAMPLES)
    assert BOOTSTRAP_SAMPLES == 4000 and row.lower_bound == bound
