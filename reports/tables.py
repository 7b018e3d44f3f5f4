"""The numbers a report shows, as plain rows: a sweep's answer per target, headline, gap matrix,
memory variants, parity, episodes, provenance."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pipeline.artifacts import PARITY
from pipeline.gate import GateResult
from reports.inputs import Evaluation, ReportInput

TRANSFERS_BELOW = 0.05
"""Verdict 'transfers': the whole 95 % CI of the gap lies below this (normalised score)."""
FAILS_FROM = 0.25
"""Verdict 'fails to transfer': the gap is at least this."""
VERDICT_RULE = (
    f"transfers: the whole 95 % CI of the gap is below {TRANSFERS_BELOW}; "
    f"inconclusive: the CI straddles {TRANSFERS_BELOW}, so it holds gaps that transfer and gaps that do not; "
    f"fails to transfer: the gap is at least {FAILS_FROM}; degrades: anything between "
    "(gaps in normalised score: 0 = the zero-action policy, 1 = the per-step maximum)"
)
PARITY_FLAG = "parity failed: numbers not trustworthy"
"""The flag on every headline row of an evaluation whose gaps were reported over a failed backend
parity check (``evaluate --allow-parity-failure``)."""
EPISODE_COLUMNS = (  # the report's episode table (the columns of episodes.parquet: pipeline.artifacts)
    "policy",
    "level",
    "seed",
    "domain",
    "episode",
    "normalised_score",
    "success",
    "return",
    "length",
    "termination",
    "torque_saturation",
    "action_smoothness",
)


MEMORY_COLUMN = "memory"
"""The episode table's extra column when a sweep input has a memory axis (after ``level``)."""


def episode_columns(evaluations: list[Evaluation]) -> tuple[str, ...]:
    """The report's episode table columns: :data:`EPISODE_COLUMNS`, with the memory variant after
    the DR level when some evaluation is a cell of a sweep with a memory axis."""
    if not any(e.memory for e in evaluations):
        return EPISODE_COLUMNS
    at = EPISODE_COLUMNS.index("level") + 1
    return (*EPISODE_COLUMNS[:at], MEMORY_COLUMN, *EPISODE_COLUMNS[at:])


def memory_scope(memory: str, level: str) -> str:
    """The name of one memory variant at one DR level in the headline and the gap matrix."""
    return f"memory {memory}, DR level {level}"


def verdict(gap: dict) -> str:
    """The headline's verdict on a gap; 'unknown' when there is no interval to judge it by (a DR
    level with one seed) unless the gap alone already fails; 'inconclusive' when the interval
    reaches both below :data:`TRANSFERS_BELOW` and above it (a gap of -0.000 [-0.079, +0.075] is
    no evidence that the policy degrades, nor that it transfers), whether or not it also reaches
    :data:`FAILS_FROM`."""
    if not math.isfinite(gap["value"]):
        return "unknown"
    bounded = math.isfinite(gap["ci_low"]) and math.isfinite(gap["ci_high"])
    if bounded and gap["ci_low"] < TRANSFERS_BELOW <= gap["ci_high"]:
        return "inconclusive"
    if gap["value"] >= FAILS_FROM:
        return "fails to transfer"
    if not bounded:
        return "unknown"
    if gap["ci_high"] < TRANSFERS_BELOW:
        return "transfers"
    return "degrades"


@dataclass(frozen=True)
class HeadlineRow:
    scope: str
    """The policy (evaluate), the DR level (sweep) or a memory variant at a DR level (sweep with a
    memory axis: :func:`memory_scope`)."""
    target: str
    gap: dict
    target_success: dict
    verdict: str
    baseline: str
    """'pass', 'fail' or '' when there is no baseline for this target."""
    baseline_note: str = ""
    flag: str = ""
    """A warning that the row's numbers cannot be trusted (:data:`PARITY_FLAG`), or ''."""


def _flag(evaluations: list[Evaluation]) -> str:
    """The flag of a headline row computed from these evaluations ('' when they can be trusted)."""
    return PARITY_FLAG if any(e.summary.parity_overridden for e in evaluations) else ""


def _evaluation_rows(report_input: ReportInput, gate: GateResult | None) -> list[HeadlineRow]:
    gate_rows = {row.target: row for row in gate.rows} if gate else {}
    flag = _flag(report_input.evaluations)
    rows = []
    for target, t in report_input.summary.targets.items():
        g = gate_rows.get(target)
        gap = t.gap.as_dict()
        rows.append(
            HeadlineRow(
                report_input.name,
                target,
                gap,
                t.success.as_dict(),
                verdict(gap),
                "" if g is None else ("fail" if g.regressed else "pass"),
                "" if g is None else (g.reason or f"increase {g.increase:+.3f}, lower bound {g.lower_bound:+.3f}"),
                flag,
            )
        )
    return rows


def headline(inputs: list[ReportInput], gates: dict[str, GateResult]) -> list[HeadlineRow]:
    """Per target, per evaluated policy (or per DR level of a sweep): the gap with its CI, a verdict,
    the check against the committed baseline where ``gates`` has one for that experiment, and a flag
    on every row of an evaluation reported over a failed parity check (for a DR level: when any of
    its cells was)."""
    rows = []
    for report_input in inputs:
        if report_input.kind == "evaluate":
            rows += _evaluation_rows(report_input, gates.get(report_input.name))
        elif report_input.summary.memory is not None:
            rows += _memory_rows(report_input)
        else:
            for level, targets in report_input.summary.levels.items():
                flag = _flag([e for e in report_input.evaluations if e.level == level])
                for target, t in targets.items():
                    gap = t.gap.as_dict()
                    rows.append(
                        HeadlineRow(
                            f"DR level {level}", target, gap, t.target_success.as_dict(), verdict(gap), "", flag=flag
                        )
                    )
    return rows


def _memory_rows(report_input: ReportInput) -> list[HeadlineRow]:
    """A sweep with a memory axis: per variant, DR level and target (a variant's cells only)."""
    rows = []
    for memory, variant in report_input.summary.memory.items():
        for level, targets in variant.levels.items():
            flag = _flag([e for e in report_input.evaluations if e.level == level and e.memory == memory])
            for target, t in targets.items():
                gap = t.gap.as_dict()
                scope = memory_scope(memory, level)
                rows.append(HeadlineRow(scope, target, gap, t.target_success.as_dict(), verdict(gap), "", flag=flag))
    return rows


@dataclass(frozen=True)
class MemoryRow:
    """One row of a memory table: a variant over every DR level (``level`` '') or at one level."""

    memory: str
    level: str
    score: dict
    gap: dict
    score_difference: dict | None
    """Target score minus the reference variant's, paired (None for the reference itself)."""
    gap_difference: dict | None
    policies: int
    episodes: int
    paired_policies: int | None
    target_success: dict
    train_s_per_iteration: float | None


def _memory_row(memory: str, level: str, gap, train_s_per_iteration: float | None) -> MemoryRow:
    return MemoryRow(
        memory,
        level,
        gap.score.as_dict(),
        gap.gap.as_dict(),
        None if gap.score_difference is None else gap.score_difference.as_dict(),
        None if gap.gap_difference is None else gap.gap_difference.as_dict(),
        gap.policies,
        gap.episodes,
        gap.paired_policies,
        gap.target_success.as_dict(),
        train_s_per_iteration,
    )


def memory_tables(inputs: list[ReportInput]) -> list[dict]:
    """Per sweep input with a memory axis: its name, reference variant, DR levels, and per target
    the rows of its memory table (each variant over every level, then at each level)."""
    out = []
    for report_input in inputs:
        summary = report_input.summary
        if report_input.kind != "sweep" or summary.memory is None:
            continue
        levels = list(dict.fromkeys(level for v in summary.memory.values() for level in v.levels))
        targets = list(dict.fromkeys(t for v in summary.memory.values() for t in v.targets))
        tables = {}
        for target in sorted(targets, key=_domain_order):
            rows = []
            for memory, variant in summary.memory.items():
                if target in variant.targets:
                    rows.append(_memory_row(memory, "", variant.targets[target], variant.train_s_per_iteration))
                for level in levels:
                    gap = variant.levels.get(level, {}).get(target)
                    if gap is not None and len(levels) > 1:
                        rows.append(_memory_row(memory, level, gap, None))
            tables[target] = rows
        out.append(
            {
                "name": report_input.name,
                "reference": summary.memory_reference,
                "levels": levels,
                "targets": tables,
                "curves": memory_curve_tables(summary),
            }
        )
    return out


@dataclass(frozen=True)
class MemoryCurveRow:
    """One memory variant along one robustness parameter, per swept value of its table (None: no
    point of the variant at that value)."""

    memory: str
    scores: list[dict | None]
    """Proxy score at each value, crossed CI over the variant's policies and the point's episodes."""
    differences: list[dict | None] | None
    """Score minus the reference variant's, paired by (DR level, seed) and episode (None: the
    reference itself)."""
    paired_policies: int | None
    """The most (DR level, seed) pairs any value's difference is over (None: the reference)."""


def memory_curve_tables(summary) -> list[dict]:
    """A memory sweep's variants along each robustness parameter (``MemoryVariant.curves``, in the
    summary's order: latency and motor lag first): the parameter, the swept values any variant has
    a point at, and a :class:`MemoryCurveRow` per variant. Empty without robustness points."""
    parameters = list(dict.fromkeys(p for v in summary.memory.values() for p in v.curves or {}))
    out = []
    for parameter in parameters:
        curves = {m: v.curves[parameter] for m, v in summary.memory.items() if parameter in (v.curves or {})}
        values = list(dict.fromkeys(s for c in curves.values() for s in c.severities))
        rows = []
        for memory, curve in curves.items():
            at = dict(zip(curve.severities, curve.points, strict=True))
            points = [at.get(s) for s in values]
            compared = memory != summary.memory_reference
            rows.append(
                MemoryCurveRow(
                    memory,
                    [None if p is None else p.score.as_dict() for p in points],
                    [_difference(p) for p in points] if compared else None,
                    max((p.paired_policies or 0 for p in points if p is not None), default=0) if compared else None,
                )
            )
        out.append({"parameter": parameter, "swept": values, "rows": rows})
    return out


def _difference(point) -> dict | None:
    if point is None or point.score_difference is None:
        return None
    d = point.score_difference.as_dict()
    return {**d, "excludes_zero": bool(d["ci_low"] > 0 or d["ci_high"] < 0)}  # NaN bounds: False


def answer_tables(inputs: list[ReportInput]) -> list[dict]:
    """Per sweep input with an answer (``SweepSummary.answer``): its name, DR levels, unconverged
    cells, and per target (in domain order) the answer's sentence, the recommended level, whether it
    beats the runner-up, each level's difference from no randomisation (``versus_none``; empty without
    a ``none`` level) and each level's target score and success (None: no converged cell)."""
    out = []
    for report_input in inputs:
        summary = report_input.summary
        if report_input.kind != "sweep" or not summary.answer:
            continue
        levels = list(summary.levels)
        rows = []
        for target in sorted(summary.answer, key=_domain_order):
            answer = summary.answer[target]
            scores = {level: answer.levels.get(level) for level in levels}
            rows.append(
                {
                    "target": target,
                    "sentence": answer.sentence(target),
                    "recommended": answer.recommended,
                    "better": answer.better,
                    "versus_none": {level: v.as_dict() for level, v in (answer.versus_none or {}).items()},
                    "levels": {
                        level: None
                        if s is None
                        else {"score": s.score.as_dict(), "success": s.success.as_dict(), "policies": s.policies}
                        for level, s in scores.items()
                    },
                }
            )
        out.append(
            {"name": report_input.name, "levels": levels, "rows": rows, "unconverged": list(summary.unconverged or ())}
        )
    return out


def omitted_sweeps(evaluations: list[Evaluation]) -> dict[str, str]:
    """Robustness sweeps the evaluate stage left out because they cannot act on the robot or task:
    parameter -> why, over every evaluation (the first reason given for a parameter)."""
    out: dict[str, str] = {}
    for evaluation in evaluations:
        for parameter, reason in evaluation.summary.omitted_sweeps.items():
            out.setdefault(parameter, reason)
    return out


def gap_matrix(inputs: list[ReportInput]) -> tuple[list[str], list[str], np.ndarray]:
    """(rows, domains, gaps): DR levels of a sweep (gaps over its seeds; with a memory axis, each
    variant at each level) and evaluated policies, x domains."""
    gaps: dict[str, dict[str, float]] = {}
    for report_input in inputs:
        if report_input.kind == "sweep" and report_input.summary.memory is not None:
            for memory, variant in report_input.summary.memory.items():
                for level, targets in variant.levels.items():
                    gaps[memory_scope(memory, level)] = {d: t.gap.value for d, t in targets.items()}
        elif report_input.kind == "sweep":
            for level, targets in report_input.summary.levels.items():
                gaps[f"DR level {level}"] = {d: t.gap.value for d, t in targets.items()}
        else:
            gaps[report_input.name] = {d: t.gap.value for d, t in report_input.summary.targets.items()}
    rows = list(gaps)
    domains = sorted({d for row in gaps.values() for d in row}, key=_domain_order)
    values = np.array([[gaps[r].get(d, np.nan) for d in domains] for r in rows], dtype=float)
    return rows, domains, values


def _domain_order(name: str) -> tuple[int, str]:
    order = ("mujoco-dr", "pybullet", "proxy-nominal", "proxy-mild", "proxy-moderate", "proxy-severe")
    return (order.index(name), name) if name in order else (len(order), name)


def parity_rows(evaluations: list[Evaluation]) -> tuple[dict | None, str]:
    """The parity table of the robot (the same for every policy of an experiment, in its JSON form)
    and where it came from."""
    for evaluation in evaluations:
        if evaluation.parity is not None:
            return evaluation.parity.to_dict(), str(evaluation.eval_dir / PARITY)
    return None, ""


def episode_records(evaluations: list[Evaluation]) -> list[dict]:
    """Episodes of every policy in every target domain (robustness-sweep points are in their curves);
    with the memory variant when the table has that column (:func:`episode_columns`)."""
    records = []
    with_memory = MEMORY_COLUMN in episode_columns(evaluations)
    for evaluation in evaluations:
        table = evaluation.episodes
        if "parameter" in table:
            table = table[table["parameter"] == ""]
        for row in table.to_dict("records"):
            records.append(
                {
                    "policy": evaluation.label,
                    "level": evaluation.level,
                    "seed": evaluation.seed,
                    "domain": row["domain"],
                    "episode": int(row["episode"]),
                    "normalised_score": round(float(row["normalised_score"]), 4),
                    "success": bool(row["success"]),
                    "return": round(float(row["return"]), 3),
                    "length": int(row["length"]),
                    "termination": row["termination"],
                    "torque_saturation": round(float(row["torque_saturation"]), 4),
                    "action_smoothness": round(float(row["action_smoothness"]), 4),
                }
            )
            if with_memory:
                records[-1][MEMORY_COLUMN] = evaluation.memory
    return records


def provenance(evaluations: list[Evaluation]) -> list[dict]:
    """Per policy: the commit, package versions, seeds, command lines, config and timings."""
    out = []
    for e in evaluations:
        train_manifest = e.train_manifest or {}
        train_summary = e.train_summary.to_dict() if e.train_summary else {}
        out.append(
            {
                "policy": e.label,
                "eval_dir": str(e.eval_dir),
                "policy_dir": str(e.policy_dir) if e.policy_dir else "not found",
                "git_commit": e.manifest.get("git_commit", "unknown"),
                "train_git_commit": train_manifest.get("git_commit", "unknown"),
                "packages": e.manifest.get("packages", {}),
                "seeds": {
                    "train": train_manifest.get("seeds", {}),
                    "evaluate": e.manifest.get("seeds", {}),
                },
                "command_lines": {
                    "train": " ".join(train_manifest.get("command_line", [])),
                    "evaluate": " ".join(e.manifest.get("command_line", [])),
                },
                "timings": {
                    "train_wall_time_s": train_summary.get("train_wall_time_s"),
                    "evaluate_wall_time_s": e.manifest.get("timings", {}).get("wall_time_s"),
                    "train_created_utc": train_manifest.get("created_utc"),
                    "evaluate_created_utc": e.manifest.get("created_utc"),
                },
                "train_config": train_manifest.get("config", {}),
                "evaluate_config": e.manifest.get("config", {}),
            }
        )
    return out
