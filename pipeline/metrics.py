"""Transfer metrics, in one module, each unit-tested against hand-computed values.

Episodes are paired: episode i in the source and in a target share the initial state, goal and
noise draws, so differences are taken per episode and resampled together (paired bootstrap).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

BOOTSTRAP_SAMPLES = 2000
CONFIDENCE = 0.95
BREAKING_FRACTION = 0.8
"""A robustness curve breaks at the first severity whose score falls below this x its nominal score."""


def normalised_score(returns: np.ndarray, zero_returns: np.ndarray, max_return: float) -> np.ndarray:
    """Per episode: 0 = the zero-action policy on the same episode, 1 = the per-step reward
    maximum at every step (the best achievable bound)."""
    returns, zero_returns = np.asarray(returns, float), np.asarray(zero_returns, float)
    return (returns - zero_returns) / np.maximum(max_return - zero_returns, 1e-9)


@dataclass(frozen=True)
class Estimate:
    """A statistic with its confidence interval; ``as_dict()`` is its JSON form in every output."""

    value: float
    """The statistic on the observed episodes."""
    low: float
    """Lower bound of its confidence interval (``ci_low`` in JSON)."""
    high: float
    """Upper bound of its confidence interval (``ci_high`` in JSON)."""

    def as_dict(self) -> dict:
        return {"value": self.value, "ci_low": self.low, "ci_high": self.high}


def _percentile_ci(samples: np.ndarray, confidence: float) -> tuple[float, float]:
    alpha = (1.0 - confidence) / 2.0
    return float(np.quantile(samples, alpha)), float(np.quantile(samples, 1.0 - alpha))


def resample_indices(rng: np.random.Generator, n: int, samples: int = BOOTSTRAP_SAMPLES) -> np.ndarray:
    """The bootstrap's draws: ``samples`` resamples of n paired items with replacement, one row each.

    Every bootstrap over episode pairs draws through here, so that one generator state gives the
    same resamples whichever statistic is computed on them."""
    return rng.integers(0, n, size=(samples, n))


def paired_bootstrap(
    source: np.ndarray,
    target: np.ndarray,
    statistic,
    rng: np.random.Generator,
    samples: int = BOOTSTRAP_SAMPLES,
    confidence: float = CONFIDENCE,
) -> Estimate:
    """``statistic(source, target)`` with a percentile CI from resampling episode pairs together."""
    source, target = np.asarray(source, float), np.asarray(target, float)
    if source.shape != target.shape or source.size == 0:
        raise ValueError("paired samples need the same, non-zero number of episodes")
    value = float(statistic(source, target))
    idx = resample_indices(rng, source.size, samples)
    boot = np.array([statistic(source[i], target[i]) for i in idx])
    low, high = _percentile_ci(boot[np.isfinite(boot)], confidence) if np.isfinite(boot).any() else (math.nan, math.nan)
    return Estimate(value, low, high)


def bootstrap_mean(values: np.ndarray, rng: np.random.Generator) -> Estimate:
    """Mean with a percentile bootstrap CI."""
    return paired_bootstrap(values, values, lambda _, v: np.mean(v), rng)


def transfer_gap(source: np.ndarray, target: np.ndarray, rng: np.random.Generator) -> Estimate:
    """Mean source score minus mean target score (positive: performance lost in the target)."""
    return paired_bootstrap(source, target, lambda s, t: np.mean(s) - np.mean(t), rng)


def transfer_ratio(source: np.ndarray, target: np.ndarray, rng: np.random.Generator) -> Estimate:
    """Mean target score over mean source score (1: nothing lost)."""

    def ratio(s, t):
        m = np.mean(s)
        return np.mean(t) / m if m != 0 else math.nan

    return paired_bootstrap(source, target, ratio, rng)


def one_sided_lower_bound(
    differences: np.ndarray,
    rng: np.random.Generator,
    samples: int = BOOTSTRAP_SAMPLES,
    confidence: float = CONFIDENCE,
) -> float:
    """Percentile-bootstrap lower bound of the mean of paired differences, one-sided: the mean is
    above it with probability ``confidence``. (The regression gate uses 4000 samples.)"""
    differences = np.asarray(differences, float)
    idx = resample_indices(rng, differences.size, samples)
    return float(np.quantile(differences[idx].mean(axis=1), 1.0 - confidence))


def wilson_interval(successes: int, n: int, confidence: float = CONFIDENCE) -> Estimate:
    """Success rate with the Wilson score interval (well behaved at 0 % and 100 %)."""
    if n == 0:
        return Estimate(math.nan, math.nan, math.nan)
    z = _z(confidence)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # At 0 or n successes the bound is exactly 0 or 1; round-off would leave 1e-17.
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == n else min(1.0, centre + half)
    return Estimate(p, low, high)


def _z(confidence: float) -> float:
    from statistics import NormalDist

    return NormalDist().inv_cdf(0.5 + confidence / 2)


def success_drop(source: np.ndarray, target: np.ndarray, rng: np.random.Generator) -> dict:
    """Source and target success rates (Wilson intervals) and their paired difference (bootstrap CI)."""
    source, target = np.asarray(source, bool), np.asarray(target, bool)
    return {
        "source": wilson_interval(int(source.sum()), source.size).as_dict(),
        "target": wilson_interval(int(target.sum()), target.size).as_dict(),
        "drop": paired_bootstrap(source, target, lambda s, t: np.mean(s) - np.mean(t), rng).as_dict(),
    }


def robustness_summary(severities, scores) -> dict:
    """Area under the score-vs-severity curve (severity rescaled to [0, 1], so the AUC is the mean
    score over the grid) and the breaking point: the first severity whose mean score falls below
    BREAKING_FRACTION x the nominal (first) score, or None."""
    severities = np.asarray(severities, float)
    scores = np.asarray(scores, float)
    span = abs(severities[-1] - severities[0])
    x = np.abs(severities - severities[0]) / span if span > 0 else np.zeros_like(severities)
    auc = float(np.sum((x[1:] - x[:-1]) * (scores[1:] + scores[:-1]) / 2)) if len(x) > 1 else float(scores[0])
    threshold = BREAKING_FRACTION * scores[0]
    below = np.flatnonzero(scores < threshold)
    breaking = float(severities[below[0]]) if below.size else None
    return {"auc": auc, "breaking_point": breaking, "nominal_score": float(scores[0])}


def replay_error(trajectory_a: np.ndarray, trajectory_b: np.ndarray) -> float:
    """RMS difference of two state trajectories (T, D) from one recorded action sequence."""
    a, b = np.asarray(trajectory_a, float), np.asarray(trajectory_b, float)
    if a.shape != b.shape:
        raise ValueError(f"trajectories differ in shape: {a.shape} vs {b.shape}")
    return float(np.sqrt(np.mean((a - b) ** 2)))


def _ranks(x: np.ndarray) -> np.ndarray:
    """Ranks starting at 1, ties given their average rank."""
    x = np.asarray(x, float)
    order = np.argsort(x, kind="mergesort")
    ranks = np.empty(len(x))
    ranks[order] = np.arange(1, len(x) + 1)
    for value in np.unique(x):
        tied = x == value
        ranks[tied] = ranks[tied].mean()
    return ranks


def pearson(x, y) -> float:
    x, y = np.asarray(x, float), np.asarray(y, float)
    if len(x) < 2 or np.std(x) == 0 or np.std(y) == 0:
        return math.nan
    return float(np.corrcoef(x, y)[0, 1])


def spearman(x, y) -> float:
    """Sim-to-target rank correlation (SRCC): Pearson correlation of the ranks."""
    return pearson(_ranks(x), _ranks(y))


def mmrv(source, target) -> float:
    """Mean maximum rank violation (Li et al., SIMPLER, 2024): for each policy i, the largest target
    score difference |t_i - t_j| over the policies j that the source ranks the other way round,
    averaged over policies. 0 = the source orders the policies exactly as the target does."""
    s, t = np.asarray(source, float), np.asarray(target, float)
    n = len(s)
    if n < 2:
        return math.nan
    worst = np.zeros(n)
    for i in range(n):
        violated = (s[i] < s) != (t[i] < t)
        if violated.any():
            worst[i] = np.max(np.abs(t[i] - t)[violated])
    return float(worst.mean())


def hierarchical_gap(
    pairs: list[tuple[np.ndarray, np.ndarray]], rng: np.random.Generator, samples: int = BOOTSTRAP_SAMPLES
) -> Estimate:
    """Mean source-minus-target score over several policies (seeds), each with paired episodes.

    The CI resamples policies, then episode pairs within each policy, so it carries the spread
    across seeds as well as across episodes."""
    gaps = [np.asarray(src, float) - np.asarray(tgt, float) for src, tgt in pairs]
    value = float(np.mean([g.mean() for g in gaps]))
    boot = np.empty(samples)
    for b in range(samples):
        picked = rng.integers(0, len(gaps), size=len(gaps))
        boot[b] = np.mean([gaps[k][rng.integers(0, len(gaps[k]), size=len(gaps[k]))].mean() for k in picked])
    low, high = _percentile_ci(boot, CONFIDENCE)
    return Estimate(value, low, high)
