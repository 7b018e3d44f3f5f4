"""Regress stage: the CI gate over evaluate outputs, and the rewriting of its committed baselines.

``regress(eval_dirs, baselines_dir, ...)`` compares each evaluation with
``<baselines_dir>/<experiment>.json`` (:func:`pipeline.gate.compare`) and can write the markdown
summary; ``baseline(eval_dirs, baselines_dir)`` writes those baselines from evaluations. Files are
read and written through :mod:`pipeline.artifacts`; the comparison itself is :mod:`pipeline.gate`.
"""

from __future__ import annotations

from pathlib import Path

from pipeline.artifacts import (
    Baseline,
    atomic_write_text,
    baseline_path,
    read_baseline,
    read_episodes,
    read_evaluation_summary,
    write_baseline,
)
from pipeline.gate import DELTA, GateError, GateResult, compare, format_markdown, make_baseline


def _baseline_of(eval_dir: Path, experiment: str | None, baselines_dir: Path) -> Baseline:
    if not experiment:
        raise GateError(f"{eval_dir}/summary.json: no experiment name (evaluated before the gate existed?)")
    path = baseline_path(baselines_dir, experiment)
    if not path.is_file():
        raise GateError(f"{path}: no baseline; create it with `make baseline`")
    return read_baseline(path)


def regress(
    eval_dirs: list[Path], baselines_dir: Path, delta: float = DELTA, summary_path: Path | None = None
) -> list[GateResult]:
    """Each evaluation against its experiment's baseline; with ``summary_path``, the markdown summary
    (:func:`pipeline.gate.format_markdown`) is written there too."""
    results = []
    for eval_dir in map(Path, eval_dirs):
        summary = read_evaluation_summary(eval_dir)
        baseline = _baseline_of(eval_dir, summary.experiment, baselines_dir)
        results.append(compare(baseline, summary, read_episodes(eval_dir), delta=delta, origin=eval_dir))
    if summary_path is not None:
        atomic_write_text(Path(summary_path), format_markdown(results) + "\n")
    return results


def baseline(eval_dirs: list[Path], baselines_dir: Path) -> list[tuple[Path, Baseline]]:
    """Write ``<baselines_dir>/<experiment>.json`` from each evaluation; returns (path, baseline) pairs."""
    written = []
    for eval_dir in map(Path, eval_dirs):
        record = make_baseline(read_evaluation_summary(eval_dir), read_episodes(eval_dir))
        path = baseline_path(baselines_dir, record.experiment)
        write_baseline(path, record)
        written.append((path, record))
    return written
