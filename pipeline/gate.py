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

The gate never passes without checking: anything it cannot compare fails, with a message naming the
experiment or the target. A NaN score or success, a target whose episode count differs from the
baseline's, a baseline target the evaluation lacks, a target the baseline lacks (unless
``allow_new_targets``), a baseline whose floor is 0 (its source never succeeded: a floor no
evaluation can fall below), and an evaluation whose gaps were reported over a failed parity check
(``parity_override``) all fail.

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
    """Why it failed, naming the target ('' when it passed)."""


@dataclass(frozen=True)
class GateResult:
    experiment: str
    source_success: float
    baseline_source_success: float
    success_floor: float
    delta: float
    rows: list[GateRow] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    """Failures of the evaluation as a whole (its source, its parity, its baseline), each naming the experiment."""

    @property
    def source_regressed(self) -> bool:
        # written so that a NaN success regresses: NaN < floor would be false
        return not self.source_success >= self.success_floor

    @property
    def failures(self) -> list[str]:
        """Every reason this evaluation fails the gate, each one line naming the experiment or target."""
        return self.problems + [f"{self.experiment}: {r.reason}" for r in self.rows if r.regressed]

    @property
    def passed(self) -> bool:
        return not self.failures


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


def _unscorable(name: str, source: np.ndarray, target: np.ndarray, base_source, base_target) -> str:
    """Why target ``name`` cannot be compared episode by episode ('' when it can)."""
    if target.size != base_target.size:
        return (
            f"{name}: {target.size} episodes, the baseline {base_target.size}; episodes pair by index, so "
            "evaluate with the baseline's episode count"
        )
    for what, scores in (
        ("its scores", target),
        ("the source scores", source),
        ("the baseline's scores", base_target),
        ("the baseline's source scores", base_source),
    ):
        bad = int(np.count_nonzero(~np.isfinite(scores)))
        if bad:
            return f"{name}: {bad} of {scores.size} of {what} are NaN or infinite: the gap cannot be compared"
    return ""


def _row(
    name: str, base: BaselineTarget, summary: EvaluationSummary, differences: np.ndarray, delta: float, rng
) -> GateRow:
    increase = float(differences.mean())
    lower = metrics.one_sided_lower_bound(differences, rng, samples=BOOTSTRAP_SAMPLES, confidence=CONFIDENCE)
    regressed = increase > delta and lower > 0.0
    reason = f"{name}: gap grew by {increase:+.3f} > {delta:g}, lower bound {lower:+.3f} > 0" if regressed else ""
    return GateRow(name, base.gap.value, summary.targets[name].gap.value, increase, lower, regressed, reason)


def _problems(baseline: Baseline, summary: EvaluationSummary) -> list[str]:
    """Failures of the evaluation as a whole, each naming the experiment."""
    name, problems = summary.name, []
    if summary.parity_overridden:
        problems.append(
            f"{name}: backend parity failed and the gaps were reported anyway (--allow-parity-failure): "
            "numbers not trustworthy"
        )
    success, floor = float(summary.source.success.value), float(baseline.source.success_floor)
    if not math.isfinite(success):
        problems.append(f"{name}: source success is NaN: nothing to hold against the floor")
    elif success < floor:
        problems.append(f"{name}: source success {success:.0%} fell below the baseline's floor {floor:.0%}")
    if not floor > 0.0:
        problems.append(
            f"{name}: the baseline's source success {baseline.source.success:.0%} gives a floor of {floor:.0%}, "
            "which no evaluation can fall below; rewrite the baseline from a policy that learns its task"
        )
    return problems


def compare(
    baseline: Baseline,
    summary: EvaluationSummary,
    episodes: pd.DataFrame,
    delta: float = DELTA,
    seed: int = 0,
    origin: object = "the evaluation",
    allow_new_targets: bool = False,
) -> GateResult:
    """Every baseline target against an evaluation (its summary and episodes table); ``origin``
    (the evaluation's folder) names it in errors. A target the baseline lacks fails unless
    ``allow_new_targets`` (then it is noted)."""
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
            reason = f"{name}: target missing from the evaluation"
            rows.append(GateRow(name, base.gap.value, math.nan, math.nan, math.nan, True, reason))
            continue
        target = _scores(episodes, name)
        base_target = np.asarray(base.scores, dtype=np.float64)
        reason = _unscorable(name, source, target, base_source, base_target)
        if reason:
            gap = summary.targets[name].gap.value
            rows.append(GateRow(name, base.gap.value, gap, math.nan, math.nan, True, reason))
            continue
        rows.append(_row(name, base, summary, (source - target) - (base_source - base_target), delta, rng))
    for name in [t for t in summary.targets if t not in baseline.targets]:
        if allow_new_targets:
            notes.append(f"target {name} has no baseline yet (allowed: --allow-new-targets)")
        else:
            reason = (
                f"{name}: new target with no baseline; rewrite the baseline (`make baseline`) "
                "or pass --allow-new-targets"
            )
            rows.append(GateRow(name, math.nan, summary.targets[name].gap.value, math.nan, math.nan, True, reason))
    return GateResult(
        experiment=summary.name,
        source_success=float(summary.source.success.value),
        baseline_source_success=float(baseline.source.success),
        success_floor=float(baseline.source.success_floor),
        delta=delta,
        rows=rows,
        notes=notes,
        problems=_problems(baseline, summary),
    )


def format_markdown(results: list[GateResult]) -> str:
    """A summary for CI logs: one table per experiment, regressions first in each verdict."""
    passed = all(r.passed for r in results)
    lines = [
        f"## Transfer-gap regression gate: {'PASSED' if passed else 'FAILED'}",
        "",
        f"A target regresses when its gap grew by more than δ and the one-sided {CONFIDENCE:.0%} paired-bootstrap "
        "lower bound of the increase is above zero; the source regresses below its success floor. Whatever the "
        "gate cannot compare (NaN, unpaired episodes, a target on one side only, a floor of 0, parity overridden) fails.",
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
            *[f"- **failed**: {problem}" for problem in result.problems],
            *([""] if result.problems else []),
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
