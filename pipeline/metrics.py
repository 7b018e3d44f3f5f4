"""Transfer metrics, in one module, each unit-tested against hand-computed values.

Episodes are paired: episode i in the source and in a target share the initial state, goal and
noise draws, so differences are taken per episode and resampled together (paired bootstrap).

Across the policies of a sweep, episodes are *crossed*, not nested: every cell is evaluated with the
same evaluation seed, so episode i is the same start for every policy. Intervals over policies and
episodes (:func:`crossed_mean`) therefore treat both as random factors of one two-way design, and
use t quantiles because a sweep has only a few seeds (``tests/analysis`` checks their coverage).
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


def _rescaled(severities: np.ndarray) -> np.ndarray:
    """Severities mapped to [0, 1] by their distance from the first (nominal) one: a decreasing
    axis (torque limit 1.0 -> 0.4) rescales like an increasing one."""
    span = abs(severities[-1] - severities[0])
    return np.abs(severities - severities[0]) / span if span > 0 else np.zeros_like(severities)


def _auc(x: np.ndarray, scores: np.ndarray) -> float:
    return float(np.sum((x[1:] - x[:-1]) * (scores[1:] + scores[:-1]) / 2)) if len(x) > 1 else float(scores[0])


def _breaking_index(means: np.ndarray) -> np.ndarray:
    """Per row of ``means`` (..., points): the index of the first point whose mean falls below
    BREAKING_FRACTION x the row's first (nominal) mean, or ``points`` when none does."""
    below = means < BREAKING_FRACTION * means[..., :1]
    return np.where(below.any(axis=-1), below.argmax(axis=-1), means.shape[-1])


def robustness_summary(severities, scores) -> dict:
    """The area under the score-vs-severity curve by the trapezoid rule, on the severity axis
    rescaled to [0, 1] (distance from the nominal severity over the grid's span), so a curve that
    keeps its score s everywhere has AUC s; on an uneven grid each point weighs by the width of its
    trapezoids, not 1/points. And the breaking point: the first severity whose mean score falls below
    BREAKING_FRACTION x the nominal (first) score, or None."""
    severities = np.asarray(severities, float)
    scores = np.asarray(scores, float)
    below = int(_breaking_index(scores))
    breaking = float(severities[below]) if below < len(scores) else None
    return {"auc": _auc(_rescaled(severities), scores), "breaking_point": breaking, "nominal_score": float(scores[0])}


def robustness_curve(
    severities,
    scores_per_point: list[np.ndarray],
    rng: np.random.Generator,
    samples: int = BOOTSTRAP_SAMPLES,
    confidence: float = CONFIDENCE,
) -> dict:
    """A robustness curve with its uncertainty, from each point's per-episode normalised scores
    (``scores_per_point[k]``: the episodes at ``severities[k]``, nominal first, in episode order).

    Returns the keys of :class:`pipeline.artifacts.RobustnessCurve` (the evaluate stage writes this
    dict as it is): ``severities``; ``mean_scores`` with percentile-bootstrap ``ci_low`` and
    ``ci_high`` per point; ``auc`` and ``breaking_point`` as :func:`robustness_summary` gives them
    on the means; ``breaking_point_ci``; ``nominal_score``.

    The bootstrap resamples episodes. When every point has the same number of episodes they are the
    same episodes (the evaluate stage pairs them by index: same start, same noise draws), so one
    draw of episode indices serves every point and the pairing between the nominal point and the
    others is kept; otherwise each point is resampled on its own. In each resample the breaking
    point is found as on the observed means, and "no break within the grid" counts as one grid step
    beyond the last severity, so the percentiles stay ordinal. ``breaking_point_ci`` holds
    ``low`` and ``high`` (the 2.5 and 97.5 percentiles of the breaking severity; ``null``: beyond the
    grid, i.e. that percentile of the resamples does not break at all) and ``no_break_fraction``
    (the share of resamples that never break). ``low`` is the break closest to nominal.
    """
    severity_list = severities.tolist() if isinstance(severities, np.ndarray) else list(severities)
    points = [np.asarray(p, float) for p in scores_per_point]
    if len(points) != len(severity_list) or not points or any(p.ndim != 1 or p.size == 0 for p in points):
        raise ValueError("robustness_curve needs one non-empty 1-D array of episode scores per severity")
    means = np.array([p.mean() for p in points])
    sizes = {p.size for p in points}
    if len(sizes) == 1:  # paired episodes: one draw of indices for every point
        idx = resample_indices(rng, sizes.pop(), samples)
        boot = np.stack([p[idx].mean(axis=1) for p in points], axis=1)
    else:
        boot = np.stack([p[resample_indices(rng, p.size, samples)].mean(axis=1) for p in points], axis=1)
    alpha = (1.0 - confidence) / 2.0
    low, high = np.quantile(boot, alpha, axis=0), np.quantile(boot, 1.0 - alpha, axis=0)
    # Percentiles of a discrete statistic (a grid index): take grid points, never interpolate.
    breaks = _breaking_index(boot)
    k_low, k_high = (int(np.quantile(breaks, q, method="inverted_cdf")) for q in (alpha, 1.0 - alpha))

    def severity(k: int) -> float | None:
        return float(severity_list[k]) if k < len(points) else None

    summary = robustness_summary(severity_list, means)
    return {
        "severities": severity_list,
        "mean_scores": means.tolist(),
        "ci_low": low.tolist(),
        "ci_high": high.tolist(),
        "auc": summary["auc"],
        "breaking_point": summary["breaking_point"],
        "breaking_point_ci": {
            "low": severity(k_low),
            "high": severity(k_high),
            "no_break_fraction": float(np.mean(breaks == len(points))),
        },
        "nominal_score": summary["nominal_score"],
    }


def replay_error(trajectory_a: np.ndarray, trajectory_b: np.ndarray) -> float:
    """RMS difference of two state trajectories (T, D) from one recorded action sequence."""
    a, b = np.asarray(trajectory_a, float), np.asarray(trajectory_b, float)
    if a.shape != b.shape:
        raise ValueError(f"trajectories differ in shape: {a.shape} vs {b.shape}")
    return float(np.sqrt(np.mean((a - b) ** 2)))


def _ranks(x: np.ndarray) -> np.ndarray:
    """Ranks along the last axis starting at 1, ties given their average rank."""
    x = np.asarray(x, float)
    less = (x[..., None, :] < x[..., :, None]).sum(axis=-1)
    equal = (x[..., None, :] == x[..., :, None]).sum(axis=-1)
    return less + (equal + 1) / 2.0


def _scalar(value: np.ndarray):
    return float(value) if np.ndim(value) == 0 else value


def pearson(x, y):
    """Pearson correlation along the last axis (one per row of a batch of resamples); NaN with
    fewer than 2 policies or no spread."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    if x.shape[-1] < 2:
        return _scalar(np.full(x.shape[:-1], math.nan))
    dx, dy = x - x.mean(axis=-1, keepdims=True), y - y.mean(axis=-1, keepdims=True)
    sxx, syy = (dx * dx).sum(axis=-1), (dy * dy).sum(axis=-1)
    # A spread of round-off alone (identical values) is no spread.
    flat = (sxx <= 1e-24 * np.maximum(1.0, (x * x).sum(axis=-1))) | (
        syy <= 1e-24 * np.maximum(1.0, (y * y).sum(axis=-1))
    )
    with np.errstate(invalid="ignore", divide="ignore"):
        r = (dx * dy).sum(axis=-1) / np.sqrt(sxx * syy)
    return _scalar(np.where(flat, math.nan, np.clip(r, -1.0, 1.0)))


def spearman(x, y):
    """Sim-to-target rank correlation (SRCC): Pearson correlation of the (average) ranks."""
    return pearson(_ranks(x), _ranks(y))


def mmrv(source, target):
    """Mean maximum rank violation (Li et al., "Evaluating Real-World Robot Manipulation Policies
    in Simulation" (SIMPLER), 2024): for each policy i, the largest target score difference
    |t_i - t_j| over the policies j that the source orders differently, averaged over policies.
    0 = the source orders the policies exactly as the target does. Along the last axis.

    Ties follow SIMPLER's reference implementation (simpler-env/SimplerEnv,
    ``simpler_env/utils/metrics.py``, ``mean_maximum_rank_violation``, commit 2cbc925): a pair
    violates when ``(s_i > s_j) != (t_i > t_j)``, strict on both sides, so a pair tied in the source
    but not in the target counts for the policy the target ranks higher (and a tie in the target
    costs |t_i - t_j| = 0)."""
    s, t = np.asarray(source, float), np.asarray(target, float)
    if s.shape[-1] < 2:
        return _scalar(np.full(s.shape[:-1], math.nan))
    violated = (s[..., :, None] > s[..., None, :]) != (t[..., :, None] > t[..., None, :])
    worst = np.where(violated, np.abs(t[..., :, None] - t[..., None, :]), 0.0).max(axis=-1)
    return _scalar(worst.mean(axis=-1))


MIN_POLICIES_FOR_CI = 3
"""Fewer policies give no interval over policies (two policies resample to one in half the draws)."""


def policy_bootstrap(
    source,
    target,
    statistic,
    rng: np.random.Generator,
    samples: int = BOOTSTRAP_SAMPLES,
    confidence: float = CONFIDENCE,
) -> Estimate:
    """``statistic(source, target)`` over policies (one mean score per policy in each), with a
    percentile CI from resampling policies with replacement; ``statistic`` works along the last
    axis (:func:`pearson`, :func:`spearman`, :func:`mmrv`). Resamples where it is undefined (no
    spread left) are dropped; NaN bounds with fewer than MIN_POLICIES_FOR_CI policies."""
    s, t = np.asarray(source, float), np.asarray(target, float)
    value = float(statistic(s, t))
    if s.size < MIN_POLICIES_FOR_CI:
        return Estimate(value, math.nan, math.nan)
    idx = resample_indices(rng, s.size, samples)
    boot = np.asarray(statistic(s[idx], t[idx]), float)
    finite = boot[np.isfinite(boot)]
    low, high = _percentile_ci(finite, confidence) if finite.size else (math.nan, math.nan)
    return Estimate(value, low, high)


def t_quantile(p: float, df: float) -> float:
    """The p-quantile of Student's t with ``df`` degrees of freedom (df may be fractional; inf
    gives the normal quantile). Pure Python: Newton's method on the CDF
    (the regularised incomplete beta function), safeguarded by bisection."""
    if not 0.0 < p < 1.0 or not df > 0:
        raise ValueError(f"t_quantile needs 0 < p < 1 and df > 0, got p={p}, df={df}")
    if p < 0.5:
        return -t_quantile(1.0 - p, df)
    if p == 0.5:
        return 0.0
    if math.isinf(df) or df > 1e7:
        return _z(2 * p - 1)
    if df == 1:
        return math.tan(math.pi * (p - 0.5))
    if df == 2:
        return (2 * p - 1) / math.sqrt(2 * p * (1 - p))
    lo, hi = 0.0, max(1.0, 2 * _z(2 * p - 1))
    while _t_cdf(hi, df) < p:
        lo, hi = hi, 2 * hi
    t = (lo + hi) / 2
    log_norm = math.lgamma((df + 1) / 2) - math.lgamma(df / 2) - 0.5 * math.log(df * math.pi)
    for _ in range(100):
        f = _t_cdf(t, df) - p
        if abs(f) < 1e-14:
            break
        lo, hi = (t, hi) if f < 0 else (lo, t)
        density = math.exp(log_norm - (df + 1) / 2 * math.log1p(t * t / df))
        step = t - f / density
        t = step if lo < step < hi else (lo + hi) / 2
        if hi - lo < 1e-13 * max(1.0, t):
            break
    return t


def _t_cdf(t: float, df: float) -> float:
    """P(T <= t) for t >= 0."""
    return 1.0 - 0.5 * _incomplete_beta(df / 2, 0.5, df / (df + t * t))


def _incomplete_beta(a: float, b: float, x: float) -> float:
    """The regularised incomplete beta function I_x(a, b), by its continued fraction (Lentz)."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    if x > (a + 1) / (a + b + 2):  # the fraction converges fast only below this: use the symmetry
        return 1.0 - _incomplete_beta(b, a, 1.0 - x)
    front = math.exp(math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x))
    tiny = 1e-300
    c, d = 1.0, 1.0 - (a + b) * x / (a + 1)
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 500):
        for numerator in (
            m * (b - m) * x / ((a + 2 * m - 1) * (a + 2 * m)),
            -(a + m) * (a + b + m) * x / ((a + 2 * m) * (a + 2 * m + 1)),
        ):
            d = 1.0 + numerator * d
            d = 1.0 / (d if abs(d) > tiny else tiny)
            c = 1.0 + numerator / c
            c = c if abs(c) > tiny else tiny
            h *= c * d
        if abs(c * d - 1.0) < 1e-16:
            break
    return front * h / a


def crossed_interval(values, confidence: float = CONFIDENCE) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mean, low, high) of the grand mean of ``values`` (..., policies, episodes): a crossed
    design, every policy evaluated on the same episodes; vectorised over the leading axes.

    The design is the two-way random-effects model without replication,
    ``x_pe = mu + a_p + b_e + e_pe`` (policy effect a; episode effect b, shared by every policy
    because the episodes are the same starts; their interaction e). The variance of the grand mean
    is ``var(a)/P + var(b)/E + var(e)/(P E)``, estimated by ``(MS_p + MS_e) / (P E)`` from the two
    main-effect mean squares (expectation: that variance plus ``var(e)/(P E)``, so slightly
    conservative, and never negative as the unbiased ``MS_p + MS_e - MS_pe`` can be).

    A sweep has few seeds, so the interval takes a t quantile, one per mean square with that mean
    square's degrees of freedom (P - 1 for policies, E - 1 for episodes):
    ``half^2 = (t_{P-1}^2 MS_p + t_{E-1}^2 MS_e) / (P E)``. It is the exact t interval when one
    factor dominates (3 seeds: t = 4.30 where a normal or a percentile bootstrap takes 1.96, and a
    bootstrap over 3 policies sees only 2/3 of their variance) and conservative between them. Why
    not the usual alternatives, measured on this model with 3 seeds x 50 episodes: nested
    resampling (seeds, then episodes within each seed, which misses the episode effect every seed
    shares) covered 77-81 % for a nominal 95 %; a two-way percentile bootstrap 77 % when seeds
    dominate; one Satterthwaite t 92.5 % in a balanced design. This interval: 95-98 %.
    With fewer than 2 policies or 2 episodes the bounds are NaN: the spread is not estimable.
    """
    x = np.asarray(values, float)
    n_p, n_e = x.shape[-2], x.shape[-1]
    mean = x.mean(axis=(-2, -1))
    if n_p < 2 or n_e < 2:
        nan = np.full(mean.shape, math.nan)
        return mean, nan, nan.copy()
    ms_p = n_e * ((x.mean(axis=-1) - mean[..., None]) ** 2).sum(axis=-1) / (n_p - 1)
    ms_e = n_p * ((x.mean(axis=-2) - mean[..., None]) ** 2).sum(axis=-1) / (n_e - 1)
    q = 0.5 + confidence / 2
    t_p, t_e = t_quantile(q, n_p - 1), t_quantile(q, n_e - 1)
    half = np.sqrt((t_p**2 * ms_p + t_e**2 * ms_e) / (n_p * n_e))
    return mean, mean - half, mean + half


def crossed_mean(values, confidence: float = CONFIDENCE) -> Estimate:
    """The grand mean of a (policies, episodes) table of crossed scores with its CI
    (:func:`crossed_interval`)."""
    mean, low, high = crossed_interval(np.asarray(values, float), confidence)
    return Estimate(float(mean), float(low), float(high))


def crossed_gap(source, target, confidence: float = CONFIDENCE) -> Estimate:
    """Mean source-minus-target score over several policies (seeds) evaluated on the same episodes:
    ``source`` and ``target`` are (policies, episodes), row p column e the score of policy p on
    episode e, the same episode in every row. The CI treats policies and episodes as crossed random
    factors (:func:`crossed_interval`), so it carries the spread across seeds and across episodes."""
    return crossed_mean(np.asarray(source, float) - np.asarray(target, float), confidence)
