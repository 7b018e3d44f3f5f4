"""Metrics against hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline import metrics


def test_normalised_score_by_hand():
    # zero-action return 10, best 110: a return of 60 is half way.
    np.testing.assert_allclose(
        metrics.normalised_score([60.0, 10.0, 110.0], [10.0, 10.0, 10.0], 110.0), [0.5, 0.0, 1.0]
    )


def test_gap_and_ratio_by_hand():
    rng = np.random.default_rng(0)
    source, target = np.array([1.0, 0.8, 0.6, 0.4]), np.array([0.5, 0.4, 0.3, 0.2])
    gap = metrics.transfer_gap(source, target, rng)
    assert gap.value == pytest.approx(0.35)  # 0.7 - 0.35
    ratio = metrics.transfer_ratio(source, target, rng)
    assert ratio.value == pytest.approx(0.5)
    # Every pair loses exactly half: the paired resampling can only give a ratio of 0.5.
    assert ratio.low == pytest.approx(0.5) and ratio.high == pytest.approx(0.5)
    assert gap.low <= gap.value <= gap.high and gap.low > 0


def test_paired_bootstrap_uses_the_pairing():
    """A constant per-episode loss has a zero-width CI when pairs are kept together, though the
    scores themselves vary widely."""
    rng = np.random.default_rng(1)
    source = rng.uniform(0, 1, 200)
    gap = metrics.transfer_gap(source, source - 0.1, rng)
    assert gap.value == pytest.approx(0.1) and gap.high - gap.low < 1e-12


def test_wilson_interval_by_hand():
    # 8 of 10 at 95 %: Wilson interval [0.4902, 0.9433] (textbook value).
    est = metrics.wilson_interval(8, 10)
    assert est.value == 0.8
    assert est.low == pytest.approx(0.4902, abs=1e-4) and est.high == pytest.approx(0.9433, abs=1e-4)
    zero = metrics.wilson_interval(0, 20)
    assert zero.low == 0.0 and 0 < zero.high < 0.2
    assert math.isnan(metrics.wilson_interval(0, 0).value)


def test_success_drop():
    rng = np.random.default_rng(0)
    out = metrics.success_drop(np.array([1, 1, 1, 1, 0]), np.array([1, 0, 0, 1, 0]), rng)
    assert out["source"]["value"] == pytest.approx(0.8) and out["target"]["value"] == pytest.approx(0.4)
    assert out["drop"]["value"] == pytest.approx(0.4)


def test_robustness_auc_is_the_trapezoid_on_an_uneven_grid():
    """The AUC weighs each point by the width of its trapezoids on the rescaled axis, not 1/points
    (HEAD's docstring called it "the mean score over the grid", which it was only on an even grid;
    the code was right, so this pins it: it catches an AUC that averages the grid's scores)."""
    severities, scores = [0.0, 0.1, 1.0], [1.0, 0.0, 1.0]
    # x = 0, 0.1, 1: 0.1 * (1 + 0) / 2 + 0.9 * (0 + 1) / 2 = 0.5, where the plain mean is 2/3
    assert metrics.robustness_summary(severities, scores)["auc"] == pytest.approx(0.5)
    rng = np.random.default_rng(0)
    curve = metrics.robustness_curve(severities, [np.full(4, s) for s in scores], rng)
    assert curve["auc"] == pytest.approx(0.5)


def test_robustness_curve_gives_each_point_and_the_breaking_point_an_interval():
    """Per point a bootstrap CI of the mean, and the breaking point's CI over episode resamples
    (HEAD has no robustness_curve: its curves carry no interval at all)."""
    rng = np.random.default_rng(2)
    severities = [0.0, 0.5, 1.0, 1.5]
    episodes = rng.uniform(0.4, 1.0, 40)  # large episode-to-episode spread
    # Every episode keeps 95 %, then 70 %, then 50 % of its nominal score: always broken from 1.0 on.
    points = [episodes, 0.95 * episodes, 0.7 * episodes, 0.5 * episodes]
    curve = metrics.robustness_curve(severities, points, rng)
    assert curve["severities"] == severities and len(curve["ci_low"]) == len(curve["ci_high"]) == 4
    for mean, low, high, point in zip(curve["mean_scores"], curve["ci_low"], curve["ci_high"], points, strict=True):
        assert mean == pytest.approx(point.mean()) and low < mean < high
    assert curve["breaking_point"] == 1.0 and curve["nominal_score"] == pytest.approx(episodes.mean())
    # The episodes are paired across points (the same starts): resampled together, every resample
    # breaks at 1.0, however much the episodes differ from one another.
    assert curve["breaking_point_ci"] == {"low": 1.0, "high": 1.0, "no_break_fraction": 0.0}


def test_robustness_curve_breaking_point_beyond_the_grid_is_explicit():
    """A resample that never breaks counts as beyond the last severity: the percentiles say null
    there and no_break_fraction says how often; a decreasing axis (torque limit) works the same."""
    rng = np.random.default_rng(3)
    severities = [1.0, 0.8, 0.6]
    flat = [np.full(30, 0.8), np.full(30, 0.8), np.full(30, 0.79)]
    curve = metrics.robustness_curve(severities, flat, rng)
    assert curve["breaking_point"] is None
    assert curve["breaking_point_ci"] == {"low": None, "high": None, "no_break_fraction": 1.0}
    # The last point sits at the threshold (0.8 x nominal) on average: about half the resamples break there.
    nominal = np.tile([0.6, 1.0], 20)
    edge = [nominal, nominal, 0.8 * nominal + np.tile([0.1, -0.1], 20)]
    curve = metrics.robustness_curve(severities, edge, rng)
    ci = curve["breaking_point_ci"]
    assert ci["low"] == 0.6 and ci["high"] is None and 0.2 < ci["no_break_fraction"] < 0.8


def test_robustness_curve_round_trips_through_its_record():
    """The dict is what the evaluate stage writes: it reads back as a RobustnessCurve unchanged."""
    from pipeline.artifacts import RobustnessCurve

    rng = np.random.default_rng(4)
    curve = metrics.robustness_curve([0, 1, 2], [rng.uniform(0, 1, 5), rng.uniform(0, 1, 5), rng.uniform(0, 1, 7)], rng)
    assert RobustnessCurve.from_dict(curve).to_dict() == curve


def test_robustness_auc_and_breaking_point_by_hand():
    severities = [0.0, 0.25, 0.5, 0.75, 1.0]
    scores = [1.0, 0.9, 0.7, 0.5, 0.1]
    out = metrics.robustness_summary(severities, scores)
    # Trapezoids of width 0.25: (1.9 + 1.6 + 1.2 + 0.6) / 2 * 0.25 = 0.6625
    assert out["auc"] == pytest.approx(0.6625)
    assert out["breaking_point"] == 0.5  # first below 0.8 x 1.0
    assert metrics.robustness_summary([0, 1], [1.0, 0.9])["breaking_point"] is None
    # A decreasing severity axis (torque limit 1.0 -> 0.4) is rescaled the same way.
    assert metrics.robustness_summary([1.0, 0.7, 0.4], [1.0, 1.0, 1.0])["auc"] == pytest.approx(1.0)


def test_replay_error_by_hand():
    a = np.zeros((4, 2))
    b = np.full((4, 2), 0.5)
    assert metrics.replay_error(a, b) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="differ in shape"):
        metrics.replay_error(a, b[:3])


def test_one_sided_lower_bound_is_the_former_gate_bootstrap_draw_for_draw():
    """The gate's 4000-sample bound through the shared resampling equals, bit for bit, the code the
    gate had before (its own rng.integers draw and row means)."""
    differences = np.random.default_rng(3).normal(0.02, 0.05, 60)
    bound = metrics.one_sided_lower_bound(differences, np.random.default_rng(0), samples=4000)
    rng = np.random.default_rng(0)
    idx = rng.integers(0, differences.size, size=(4000, differences.size))
    assert bound == float(np.quantile(differences[idx].mean(axis=1), 0.05))
    assert bound < differences.mean()


def test_one_sided_lower_bound_by_hand_and_the_shared_draws():
    # A constant paired difference: every resample has that mean.
    assert metrics.one_sided_lower_bound(np.full(20, 0.3), np.random.default_rng(0)) == pytest.approx(0.3)
    # The same generator state gives the same resamples to every bootstrap.
    a = metrics.resample_indices(np.random.default_rng(5), 7, 11)
    b = np.random.default_rng(5).integers(0, 7, size=(11, 7))
    assert a.shape == (11, 7) and (a == b).all()


def test_t_quantile_matches_the_tables():
    """Student's t quantiles (two-sided 95 %: p = 0.975) against printed tables, and the normal limit."""
    table = {1: 12.7062, 2: 4.3027, 3: 3.1824, 5: 2.5706, 10: 2.2281, 30: 2.0423, 120: 1.9799}
    for df, value in table.items():
        assert metrics.t_quantile(0.975, df) == pytest.approx(value, abs=1e-4)
    assert metrics.t_quantile(0.95, 4) == pytest.approx(2.1318, abs=1e-4)
    assert metrics.t_quantile(0.025, 7) == pytest.approx(-metrics.t_quantile(0.975, 7))
    assert metrics.t_quantile(0.975, math.inf) == pytest.approx(1.95996, abs=1e-5)
    # a fractional df lies between its integer neighbours
    assert metrics.t_quantile(0.975, 3) < metrics.t_quantile(0.975, 2.5) < metrics.t_quantile(0.975, 2)


def _crossed_draws(rng, replications, seeds, episodes, seed_sd, episode_sd, noise_sd, mean_gap):
    """Paired differences from a crossed random-effects model: policy (seed) effect, episode effect
    shared by every policy (the same starts), and their interaction."""
    return (
        mean_gap
        + seed_sd * rng.standard_normal((replications, seeds, 1))
        + episode_sd * rng.standard_normal((replications, 1, episodes))
        + noise_sd * rng.standard_normal((replications, seeds, episodes))
    )


@pytest.mark.parametrize(
    ("case", "seed_sd", "episode_sd", "noise_sd"),
    [("seed-dominated", 0.10, 0.02, 0.02), ("episode-dominated", 0.005, 0.10, 0.05), ("balanced", 0.05, 0.05, 0.05)],
)
def test_the_sweep_gap_interval_covers_the_true_gap(case, seed_sd, episode_sd, noise_sd):
    """Coverage of the sweep's gap CI (3 seeds x 50 crossed episodes, the default sweep) by
    simulation from a known crossed model: at least 93 % for a nominal 95 %.

    Catches the nested bootstrap of HEAD (metrics.hierarchical_gap: seeds resampled, then episodes
    within each seed, as if every seed had its own episodes, which ignores the episode effect they
    share and treats 3 seeds as a population): measured on this model it covered 77 % (seed-
    dominated) and 81 % (episode-dominated) with 3 seeds, 57 % and 86 % with 2. A two-way percentile
    bootstrap also fails the seed-dominated case (77 %), and one Satterthwaite t the balanced one
    (92.5 %, measured with 10000 replications). Monte-Carlo error: 1000 replications give a standard error of 0.7 % at 95 %, so 93 % is 2.9
    standard errors below nominal; the draws are seeded, the result is the same on every run."""
    rng = np.random.default_rng(12)
    differences = _crossed_draws(rng, 1000, 3, 50, seed_sd, episode_sd, noise_sd, mean_gap=0.2)
    mean, low, high = metrics.crossed_interval(differences)
    coverage = float(np.mean((low <= 0.2) & (high >= 0.2)))
    assert coverage >= 0.93, f"{case}: {coverage:.3f}"
    assert coverage <= 0.99, f"{case}: {coverage:.3f} (far too wide to be useful)"
    np.testing.assert_allclose(mean, differences.mean(axis=(1, 2)))


def test_crossed_gap_by_hand():
    """Three seeds whose gaps differ (0.5, 0.3, 0.4) and two identical episodes: mean 0.4,
    MS_seed = 2 x 0.02 / 2 = 0.02, MS_episode = 0, half-width t_2 sqrt(MS_seed / 6) with
    t_2 = 4.3027: 0.4 +- 0.2484. HEAD's nested bootstrap gave the range of the seed means instead, [0.3, 0.5], a
    "95 % interval" from three numbers."""
    gaps = np.array([0.5, 0.3, 0.4])
    source = np.ones((3, 2))
    target = source - gaps[:, None]
    gap = metrics.crossed_gap(source, target)
    half = 4.302652729749462 * math.sqrt(0.02 / 6)
    assert gap.value == pytest.approx(0.4)
    assert gap.low == pytest.approx(0.4 - half) and gap.high == pytest.approx(0.4 + half)
    # Nothing varies: a zero-width interval. One seed: the spread over seeds is not estimable.
    constant = metrics.crossed_gap(source, source - 0.1)
    assert constant.low == pytest.approx(0.1) and constant.high == pytest.approx(0.1)
    one = metrics.crossed_gap(source[:1], target[:1])
    assert one.value == pytest.approx(0.5) and math.isnan(one.low) and math.isnan(one.high)


def _simpler_mmrv(perf_sim, perf_real) -> float:
    """SIMPLER's reference MMRV (simpler-env/SimplerEnv, simpler_env/utils/metrics.py), transcribed."""
    violations = []
    for i in range(len(perf_sim)):
        worst = 0.0
        for j in range(len(perf_sim)):
            if (perf_sim[i] > perf_sim[j]) != (perf_real[i] > perf_real[j]):
                worst = max(worst, abs(perf_real[i] - perf_real[j]))
        violations.append(worst)
    return float(np.mean(violations))


def test_mmrv_treats_ties_as_simpler_does():
    """A pair tied in the source but not in the target counts for the policy the target ranks higher,
    as in SIMPLER's code. HEAD charged it to the lower one and gave 1/3 here instead of 0.7/3."""
    source, target = [0.5, 0.5, 0.9], [0.2, 0.6, 0.3]
    # policy 1 violates with 0 (tie vs 0.6 > 0.2: 0.4) and 2 (0.3); policy 2 with 1 (0.3); policy 0 with none
    assert metrics.mmrv(source, target) == pytest.approx(0.7 / 3)
    rng = np.random.default_rng(0)
    for _ in range(50):  # coarse scores: many ties on either side
        s, t = rng.integers(0, 4, 7) / 4, rng.integers(0, 4, 7) / 4
        assert metrics.mmrv(s, t) == pytest.approx(_simpler_mmrv(s, t))


def test_correlations_work_on_batches_of_resamples():
    """pearson, spearman and mmrv along the last axis: a batch gives each row's scalar value."""
    rng = np.random.default_rng(1)
    s, t = rng.uniform(0, 1, (20, 6)), rng.uniform(0, 1, (20, 6))
    s[3] = 0.5  # no spread: undefined
    for f in (metrics.pearson, metrics.spearman, metrics.mmrv):
        batch = f(s, t)
        np.testing.assert_allclose(batch, [f(a, b) for a, b in zip(s, t, strict=True)], equal_nan=True)
    assert math.isnan(metrics.pearson(s[3], t[3])) and math.isnan(metrics.spearman(s[3], t[3]))
    assert metrics.spearman([1, 2, 2, 3], [1, 2, 2, 3]) == pytest.approx(1.0)


def test_policy_bootstrap_gives_srcc_pearson_and_mmrv_intervals():
    """Bootstrap CIs over policies (HEAD reported the three statistics bare)."""
    rng = np.random.default_rng(5)
    source = np.linspace(0.1, 0.9, 9)
    same_order = metrics.policy_bootstrap(source, 2 * source, metrics.spearman, rng)
    assert (same_order.value, same_order.low, same_order.high) == pytest.approx((1.0, 1.0, 1.0))
    assert metrics.policy_bootstrap(source, 2 * source, metrics.mmrv, rng).high == pytest.approx(0.0)
    noisy = source + rng.normal(0, 0.2, 9)
    for f in (metrics.pearson, metrics.spearman, metrics.mmrv):
        est = metrics.policy_bootstrap(source, noisy, f, rng)
        assert est.value == pytest.approx(f(source, noisy)) and est.low <= est.value <= est.high
        assert est.high - est.low > 0.01
    two = metrics.policy_bootstrap(source[:2], noisy[:2], metrics.pearson, rng)
    assert math.isnan(two.low) and math.isnan(two.high)
