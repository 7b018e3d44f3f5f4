"""The regression gate on the transfer gap: an evaluation against its committed baseline.

A baseline (:class:`pipeline.artifacts.Baseline`) keeps, per target, the gap with its CI and the
per-episode normalised scores it came from, and the source success with a floor. A target
regresses when both hold:

- its gap grew by more than ``delta`` (normalised score), and
- the one-sided 95 % paired-bootstrap interval of the increase excludes zero.

Episodes pair by index: the same evaluation seed gives the same initial states, goals and noise
draws, so the increase is resampled as one difference per episode pair,
``(s_i - t_i) - (s_base_i - t_base_i)``. The margin keeps a real but tiny drift (a different CPU's
rounding changes the trained weights) from failing CI; the interval keeps noise from failing it.
The source success regresses when it falls below the baseline's floor.

Pure analysis: records in, a verdict out. The files are read and written through
:mod:`pipeline.artifacts` by the regress stage (:mod:`pipeline.stages.regress`) and the report.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from pipeline import metrics
from pipeline.artifacts import SOURCE_DOMAIN, Baseline, BaselineSource, BaselineTarget, EvaluationSummary

DELTA = 0.05
"""Default margin on the gap increase, in normalised score (0 = zero-action policy, 1 = maximum)."""
CONFIDENCE = metrics.CONFIDENCE
FLOOR_MARGIN = 0.10
"""The source-success floor sits this far below the baseline's source success."""
BOOTSTRAP_SAMPLES = 4000
"""Resamples of the gate's one-sided bound (the CIs of the outputs use metrics.BOOTSTRAP_SAMPLES)."""


class GateError(ValueError):
    """The gate cannot compare these inputs (no baseline, unpaired episode counts); the message says why."""


@dataclass(frozen=True)
class GateRow:
    target: str
    baseline_gap: float
    gap: float
    increase: float
    lower_bound: float
    """One-sided lower confidence bound of the increase (nan when it cannot be computed)."""
    regressed: bool
    reason: str = ""


@dataclass(frozen=True)
class GateResult:
    experiment: str
    source_success: float
    baseline_source_success: float
    success_floor: float
    delta: float
    rows: list[GateRow] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    @property
    def source_regressed(self) -> bool:
        return self.source_success < self.success_floor

    @property
    def passed(self) -> bool:
        return not self.source_regressed and not any(r.regressed for r in self.rows)


def _scores(episodes: pd.DataFrame, domain: str) -> np.ndarray:
    rows = episodes[episodes["domain"] == domain].sort_values("episode")
    return rows["normalised_score"].to_numpy(dtype=np.float64)


def _rounded(scores: np.ndarray) -> tuple[float, ...]:
    return tuple(round(float(x), 6) for x in scores)


def make_baseline(summary: EvaluationSummary, episodes: pd.DataFrame, created_utc: str | None = None) -> Baseline:
    """The baseline of one evaluation (its summary and its episodes table)."""
    success = float(summary.source.success.value)
    targets = {
        name: BaselineTarget(gap=target.gap, success=target.success.value, scores=_rounded(_scores(episodes, name)))
        for name, target in summary.targets.items()
    }
    return Baseline(
        experiment=summary.name,
        robot=summary.robot,
        task=summary.task,
        evaluation_seed=summary.seed,
        episodes=summary.episodes,
        created_utc=created_utc or time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        source=BaselineSource(
            success=success,
            success_floor=round(max(0.0, success - FLOOR_MARGIN), 3),
            scores=_rounded(_scores(episodes, SOURCE_DOMAIN)),
        ),
        targets=targets,
    )


def _row(
    name: str, base: BaselineTarget, summary: EvaluationSummary, differences: np.ndarray, delta: float, rng
) -> GateRow:
    increase = float(differences.mean())
    lower = metrics.one_sided_lower_bound(differences, rng, samples=BOOTSTRAP_SAMPLES, confidence=CONFIDENCE)
    regressed = increase > delta and lower > 0.0
    reason = f"gap grew by {increase:+.3f} > {delta:g}, lower bound {lower:+.3f} > 0" if regressed else ""
    return GateRow(name, base.gap.value, summary.targets[name].gap.value, increase, lower, regressed, reason)


def compare(
    baseline: Baseline,
    summary: EvaluationSummary,
    episodes: pd.DataFrame,
    delta: float = DELTA,
    seed: int = 0,
    origin: object = "the evaluation",
) -> GateResult:
    """Every baseline target against an evaluation (its summary and episodes table); ``origin``
    (the evaluation's folder) names it in errors."""
    source = _scores(episodes, SOURCE_DOMAIN)
    base_source = np.asarray(baseline.source.scores, dtype=np.float64)
    if source.size != base_source.size:
        raise GateError(
            f"{origin}: {source.size} source episodes, the baseline {base_source.size}; "
            "evaluate with the baseline's episode count or rewrite it with `make baseline`"
        )
    notes = []
    if summary.seed != baseline.evaluation_seed:
        notes.append(
            f"evaluation seed {summary.seed} differs from the baseline's {baseline.evaluation_seed}: "
            "episodes are compared unpaired"
        )
    rng = np.random.default_rng(seed)
    rows = []
    for name, base in baseline.targets.items():
        if name not in summary.targets:
            rows.append(GateRow(name, base.gap.value, math.nan, math.nan, math.nan, True, "target missing"))
            continue
        target = _scores(episodes, name)
        base_target = np.asarray(base.scores, dtype=np.float64)
        rows.append(_row(name, base, summary, (source - target) - (base_source - base_target), delta, rng))
    for name in sorted(set(summary.targets) - set(baseline.targets)):
        notes.append(f"target {name} has no baseline yet")
    return GateResult(
        experiment=summary.name,
        source_success=float(summary.source.success.value),
        baseline_source_success=float(baseline.source.success),
        success_floor=float(baseline.source.success_floor),
        delta=delta,
        rows=rows,
        notes=notes,
    )


def format_markdown(results: list[GateResult]) -> str:
    """A summary for CI logs: one table per experiment, regressions first in each verdict."""
    passed = all(r.passed for r in results)
    lines = [
        f"## Transfer-gap regression gate: {'PASSED' if passed else 'FAILED'}",
        "",
        f"A target regresses when its gap grew by more than δ and the one-sided {CONFIDENCE:.0%} paired-bootstrap "
        "lower bound of the increase is above zero; the source regresses below its success floor.",
        "",
    ]
    for result in results:
        verdict = "passed" if result.passed else "**REGRESSED**"
        source = "below floor" if result.source_regressed else "ok"
        lines += [
            f"### {result.experiment}: {verdict}",
            "",
            f"Source success {result.source_success:.0%} (baseline {result.baseline_source_success:.0%}, "
            f"floor {result.success_floor:.0%}): {source}. δ = {result.delta:g}.",
            "",
            "| target | baseline gap | gap | increase | lower bound | verdict |",
            "|---|---:|---:|---:|---:|---|",
        ]
        for row in result.rows:
            status = f"**regressed** ({row.reason})" if row.regressed else "ok"
            lines.append(
                f"| {row.target} | {row.baseline_gap:+.3f} | {row.gap:+.3f} | {row.increase:+.3f} | "
                f"{row.lower_bound:+.3f} | {status} |"
            )
        lines += [f"- note: {note}" for note in result.notes]
        lines.append("")
    return "\n".join(lines)
