"""What a report is built from: evaluate and sweep output folders, read through :mod:`pipeline.artifacts`.

An evaluate folder gives one :class:`Evaluation`; a sweep folder gives one per finished cell (its
``cells/<level>-seed<seed>/eval``, or ``cells/<memory>-<level>-seed<seed>/eval`` with a memory
axis), with the sweep's own summary for the per-level gaps, the memory variants' comparison and the
correlations. Optional files (trajectories, parity, training logs) may be missing in outputs of
older versions; the report then says so in the section instead of failing. A file that is there
but malformed is an :class:`~pipeline.artifacts.ArtifactError` naming the file and the field.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from pipeline.artifacts import (
    CellRecord,
    EvaluationSummary,
    ParityRecord,
    SweepSummary,
    TrainSummary,
    experiment_name,
    read_episodes,
    read_evaluation_summary,
    read_manifest,
    read_parity,
    read_result_summary,
    read_train_log,
    read_train_summary,
    read_trajectories,
)


class ReportError(ValueError):
    """The report cannot be built from these folders (none given, not an output folder, no finished
    sweep cell); the message names the folder and the problem."""


@dataclass(frozen=True)
class Evaluation:
    """One policy evaluated in every domain."""

    label: str
    """The policy's name in the report: the experiment, or the sweep cell."""
    level: str
    """The DR level it was trained with ('' outside a sweep)."""
    seed: int | None
    eval_dir: Path
    summary: EvaluationSummary
    episodes: pd.DataFrame
    manifest: dict
    policy_dir: Path | None = None
    train_summary: TrainSummary | None = None
    train_manifest: dict | None = None
    train_log: pd.DataFrame | None = None
    parity: ParityRecord | None = None
    trajectories: pd.DataFrame | None = None
    memory: str = ""
    """The policy memory variant of its sweep cell ('' outside a sweep with a memory axis)."""


@dataclass(frozen=True)
class ReportInput:
    kind: str
    """'evaluate' or 'sweep'."""
    path: Path
    name: str
    summary: EvaluationSummary | SweepSummary
    evaluations: list[Evaluation]
    failed_cells: list[CellRecord] = field(default_factory=list)


def _policy_dir(eval_dir: Path, summary: EvaluationSummary) -> Path | None:
    """The trained policy folder an evaluation came from: its sibling in a sweep cell, or the path
    the evaluate stage recorded (relative to where it ran, usually the repository root)."""
    for candidate in (eval_dir.parent / "policy", Path(summary.policy)):
        if (candidate / "summary.json").is_file():
            return candidate
    return None


def load_evaluation(
    eval_dir: Path, label: str | None = None, level: str = "", seed: int | None = None, memory: str = ""
) -> Evaluation:
    eval_dir = Path(eval_dir)
    summary = read_evaluation_summary(eval_dir)
    policy_dir = _policy_dir(eval_dir, summary)
    return Evaluation(
        label=label or experiment_name(summary.experiment, summary.task),
        level=level,
        seed=seed,
        eval_dir=eval_dir,
        summary=summary,
        episodes=read_episodes(eval_dir),
        manifest=read_manifest(eval_dir, required=False) or {},
        policy_dir=policy_dir,
        train_summary=read_train_summary(policy_dir, required=False) if policy_dir else None,
        train_manifest=read_manifest(policy_dir, required=False) if policy_dir else None,
        train_log=read_train_log(policy_dir, required=False) if policy_dir else None,
        parity=read_parity(eval_dir, required=False),
        trajectories=read_trajectories(eval_dir, required=False),
        memory=memory,
    )


def _load_sweep(path: Path, summary: SweepSummary) -> ReportInput:
    evaluations, failed = [], []
    for cell in summary.cells:
        if not cell.ok:
            failed.append(cell)
            continue
        cell_dir = path / "cells" / cell.cell
        evaluations.append(load_evaluation(cell_dir / "eval", cell.cell, str(cell.level), cell.seed, cell.memory or ""))
    if not evaluations:
        raise ReportError(f"{path}: the sweep has no finished cell to report")
    return ReportInput("sweep", path, summary.experiment or path.name, summary, evaluations, failed)


def load_input(path: Path) -> ReportInput:
    """An evaluate or a sweep output folder."""
    path = Path(path)
    if not path.is_dir():
        raise ReportError(f"{path}: no such folder (expected an evaluate or a sweep output)")
    summary = read_result_summary(path)
    if isinstance(summary, SweepSummary):
        return _load_sweep(path, summary)
    evaluation = load_evaluation(path)
    return ReportInput("evaluate", path, evaluation.label, summary, [evaluation])
