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
