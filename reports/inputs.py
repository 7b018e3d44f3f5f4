"""What a report is built from: evaluate and sweep output folders, read as files.

An evaluate folder gives one :class:`Evaluation`; a sweep folder gives one per finished cell (its
``cells/<level>-seed<seed>/eval``), with the sweep's own summary for the per-level gaps and the
correlations. Optional files (trajectories, parity, training logs) may be missing in outputs of
older versions; the report then says so in the section instead of failing.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd


class ReportError(ValueError):
    """The report cannot be built from these folders; the message names the file and the problem."""


@dataclass(frozen=True)
class Evaluation:
    """One policy evaluated in every domain."""

    label: str
    """The policy's name in the report: the experiment, or the sweep cell."""
    level: str
    """The DR level it was trained with ('' outside a sweep)."""
    seed: int | None
    eval_dir: Path
    summary: dict
    episodes: pd.DataFrame
    manifest: dict
    policy_dir: Path | None = None
    train_summary: dict | None = None
    train_manifest: dict | None = None
    train_log: pd.DataFrame | None = None
    parity: dict | None = None
    trajectories: pd.DataFrame | None = None


@dataclass(frozen=True)
class ReportInput:
    kind: str
    """'evaluate' or 'sweep'."""
    path: Path
    name: str
    summary: dict
    evaluations: list[Evaluation]
    failed_cells: list[dict] = field(default_factory=list)


def read_json(path: Path, required: bool = True) -> dict | None:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        if required:
            raise ReportError(f"{path}: missing") from None
        return None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ReportError(f"{path}: not valid JSON ({exc})") from None


def read_parquet(path: Path, required: bool = True) -> pd.DataFrame | None:
    if not path.is_file():
        if required:
            raise ReportError(f"{path}: missing")
        return None
    try:
        return pd.read_parquet(path)
    except (OSError, ValueError) as exc:
        raise ReportError(f"{path}: unreadable Parquet ({str(exc).splitlines()[0]})") from None


def _policy_dir(eval_dir: Path, summary: dict) -> Path | None:
    """The trained policy folder an evaluation came from: its sibling in a sweep cell, or the path
    the evaluate stage recorded (relative to where it ran, usually the repository root)."""
    for candidate in (eval_dir.parent / "policy", Path(summary.get("policy", ""))):
        if (candidate / "summary.json").is_file():
            return candidate
    return None


def load_evaluation(eval_dir: Path, label: str | None = None, level: str = "", seed: int | None = None) -> Evaluation:
    eval_dir = Path(eval_dir)
    summary = read_json(eval_dir / "summary.json")
    if "targets" not in summary or "source" not in summary:
        raise ReportError(f"{eval_dir}/summary.json: not an evaluate summary (no 'source' or 'targets')")
    policy_dir = _policy_dir(eval_dir, summary)
    return Evaluation(
        label=label or summary.get("experiment") or summary.get("task", eval_dir.name),
        level=level,
        seed=seed,
        eval_dir=eval_dir,
        summary=summary,
        episodes=read_parquet(eval_dir / "episodes.parquet"),
        manifest=read_json(eval_dir / "manifest.json", required=False) or {},
        policy_dir=policy_dir,
        train_summary=read_json(policy_dir / "summary.json", required=False) if policy_dir else None,
        train_manifest=read_json(policy_dir / "manifest.json", required=False) if policy_dir else None,
        train_log=read_parquet(policy_dir / "train_log.parquet", required=False) if policy_dir else None,
        parity=read_json(eval_dir / "parity.json", required=False),
        trajectories=read_parquet(eval_dir / "trajectories.parquet", required=False),
    )


def load_input(path: Path) -> ReportInput:
    """An evaluate or a sweep output folder."""
    path = Path(path)
    if not path.is_dir():
        raise ReportError(f"{path}: no such folder (expected an evaluate or a sweep output)")
    summary = read_json(path / "summary.json")
    if "cells" in summary:
        evaluations, failed = [], []
        for cell in summary["cells"]:
            if cell.get("status") != "ok":
                failed.append(cell)
                continue
            cell_dir = path / "cells" / cell["cell"]
            evaluations.append(load_evaluation(cell_dir / "eval", cell["cell"], str(cell["level"]), cell["seed"]))
        if not evaluations:
            raise ReportError(f"{path}: the sweep has no finished cell to report")
        name = summary.get("experiment") or path.name
        return ReportInput("sweep", path, name, summary, evaluations, failed)
    if "targets" in summary:
        evaluation = load_evaluation(path)
        return ReportInput("evaluate", path, evaluation.label, summary, [evaluation])
    raise ReportError(f"{path}/summary.json: neither an evaluate nor a sweep summary")
