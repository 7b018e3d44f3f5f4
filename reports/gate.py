"""The regression gate on the transfer gap: an evaluate output against a committed baseline.

A baseline (``reports/baselines/<experiment>.json``) keeps, per target, the gap with its CI and the
per-episode normalised scores it came from, and the source success with a floor. A target
regresses when both hold:

- its gap grew by more than ``delta`` (normalised score), and
- the one-sided 95 % paired-bootstrap interval of the increase excludes zero.

Episodes pair by index: the same evaluation seed gives the same initial states, goals and noise
draws, so the increase is resampled as one difference per episode pair,
``(s_i - t_i) - (s_base_i - t_base_i)``. The margin keeps a real but tiny drift (a different CPU's
rounding changes the trained weights) from failing CI; the interval keeps noise from failing it.
The source success regresses when it falls below the baseline's floor.

Reads files only (numpy, pandas, json).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from reports.inputs import read_json, read_parquet

DELTA = 0.05
"""Default margin on the gap increase, in normalised score (0 = zero-action policy, 1 = maximum)."""
CONFIDENCE = 0.95
FLOOR_MARGIN = 0.10
"""The source-success floor sits this far below the baseline's source success."""
BOOTSTRAP_SAMPLES = 4000
SOURCE = "mujoco"
BASELINES_DIR = Path(__file__).resolve().parent / "baselines"


class GateError(ValueError):
    """The gate cannot compare these inputs (missing files, unpaired episode counts); the message says why."""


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


def _read_eval(eval_dir: Path) -> tuple[dict, pd.DataFrame]:
    eval_dir = Path(eval_dir)
    summary = read_json(eval_dir / "summary.json")
    if "targets" not in summary:
        raise GateError(f"{eval_dir}/summary.json: not an evaluate summary (no 'targets')")
    return summary, read_parquet(eval_dir / "episodes.parquet")


def _scores(episodes: pd.DataFrame, domain: str) -> np.ndarray:
    rows = episodes[episodes["domain"] == domain].sort_values("episode")
    return rows["normalised_score"].to_numpy(dtype=np.float64)


def experiment_name(summary: dict) -> str:
    return summary.get("experiment") or summary["task"]


def make_baseline(eval_dir: Path) -> dict:
    """The baseline record of one evaluate output."""
    summary, episodes = _read_eval(eval_dir)
    success = float(summary["source"]["success"]["value"])
    targets = {}
    for name, target in summary["targets"].items():
        targets[name] = {
            "gap": target["gap"],
            "success": target["success"]["value"],
            "scores": [round(float(x), 6) for x in _scores(episodes, name)],
        }
    return {
        "experiment": experiment_name(summary),
        "robot": summary["robot"],
        "task": summary["task"],
        "evaluation_seed": summary["seed"],
        "episodes": summary["episodes"],
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "source": {
            "success": success,
            "success_floor": round(max(0.0, success - FLOOR_MARGIN), 3),
            "scores": [round(float(x), 6) for x in _scores(episodes, SOURCE)],
        },
        "targets": targets,
    }


def load_baseline(path: Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise GateError(f"{path}: no baseline; create it with `make baseline`")
    baseline = read_json(path)
    for key in ("experiment", "source", "targets"):
        if key not in baseline:
            raise GateError(f"{path}: not a baseline (no '{key}')")
    return baseline


def one_sided_lower_bound(differences: np.ndarray, rng: np.random.Generator, confidence: float = CONFIDENCE) -> float:
    """Percentile-bootstrap lower bound of the mean of paired differences, one-sided."""
    idx = rng.integers(0, differences.size, size=(BOOTSTRAP_SAMPLES, differences.size))
    return float(np.quantile(differences[idx].mean(axis=1), 1.0 - confidence))


def compare(baseline: dict, eval_dir: Path, delta: float = DELTA, seed: int = 0) -> GateResult:
    """Every baseline target against the evaluation in ``eval_dir``."""
    summary, episodes = _read_eval(eval_dir)
    source = _scores(episodes, SOURCE)
    base_source = np.asarray(baseline["source"]["scores"], dtype=np.float64)
    if source.size != base_source.size:
        raise GateError(
            f"{eval_dir}: {source.size} source episodes, the baseline {base_source.size}; "
            "evaluate with the baseline's episode count or rewrite it with `make baseline`"
        )
    notes = []
    if summary["seed"] != baseline.get("evaluation_seed"):
        notes.append(
            f"evaluation seed {summary['seed']} differs from the baseline's {baseline.get('evaluation_seed')}: "
            "episodes are compared unpaired"
        )
    rng = np.random.default_rng(seed)
    rows = []
    for name, base in baseline["targets"].items():
        if name not in summary["targets"]:
            rows.append(GateRow(name, base["gap"]["value"], math.nan, math.nan, math.nan, True, "target missing"))
            continue
        target = _scores(episodes, name)
        base_target = np.asarray(base["scores"], dtype=np.float64)
        differences = (source - target) - (base_source - base_target)
        increase = float(differences.mean())
        lower = one_sided_lower_bound(differences, rng)
        regressed = increase > delta and lower > 0.0
        reason = f"gap grew by {increase:+.3f} > {delta:g}, lower bound {lower:+.3f} > 0" if regressed else ""
        rows.append(
            GateRow(
                name, base["gap"]["value"], summary["targets"][name]["gap"]["value"], increase, lower, regressed, reason
            )
        )
    for name in sorted(set(summary["targets"]) - set(baseline["targets"])):
        notes.append(f"target {name} has no baseline yet")
    return GateResult(
        experiment=experiment_name(summary),
        source_success=float(summary["source"]["success"]["value"]),
        baseline_source_success=float(baseline["source"]["success"]),
        success_floor=float(baseline["source"]["success_floor"]),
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
