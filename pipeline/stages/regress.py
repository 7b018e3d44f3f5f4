"""Regress stage: the CI gate over evaluate outputs, and the rewriting of its committed baselines.

``regress(eval_dirs, baselines_dir, ...)`` compares each evaluation with
``<baselines_dir>/<experiment>.json`` (:func:`pipeline.gate.compare`) and can write the markdown
summary; ``baseline(eval_dirs, baselines_dir)`` writes those baselines from evaluations, and refuses
one whose policy did not learn its task (a baseline with no source success can never fail). Files
are read and written through :mod:`pipeline.artifacts`; the comparison itself is :mod:`pipeline.gate`.
"""

from __future__ import annotations

from pathlib import Path

from pipeline.artifacts import (
    ArtifactError,
    Baseline,
    EvaluationSummary,
    atomic_write_text,
    baseline_path,
    read_baseline,
    read_episodes,
    read_evaluation_summary,
    read_train_config,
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
    eval_dirs: list[Path],
    baselines_dir: Path,
    delta: float = DELTA,
    summary_path: Path | None = None,
    allow_new_targets: bool = False,
) -> list[GateResult]:
    """Each evaluation against its experiment's baseline; with ``summary_path``, the markdown summary
    (:func:`pipeline.gate.format_markdown`) is written there too. A target the baseline lacks fails
    unless ``allow_new_targets``."""
    results = []
    for eval_dir in map(Path, eval_dirs):
        summary = read_evaluation_summary(eval_dir)
        baseline = _baseline_of(eval_dir, summary.experiment, baselines_dir)
        episodes = read_episodes(eval_dir)
        results.append(
            compare(baseline, summary, episodes, delta=delta, origin=eval_dir, allow_new_targets=allow_new_targets)
        )
    if summary_path is not None:
        atomic_write_text(Path(summary_path), format_markdown(results) + "\n")
    return results


def _success_threshold(summary: EvaluationSummary) -> float:
    """``train.success_threshold`` of the policy an evaluation came from (its summary's ``policy``
    folder, as the evaluate stage was given it)."""
    config = read_train_config(Path(summary.policy))
    threshold = config.sections.get("train", {}).get("success_threshold")
    if isinstance(threshold, bool) or not isinstance(threshold, (int, float)):
        path = Path(summary.policy) / "config.json"
        raise ArtifactError(f"{path}: train.success_threshold: expected a number, got {threshold!r}")
    return float(threshold)


def check_baselinable(summary: EvaluationSummary) -> None:
    """Refuse to baseline an evaluation whose source success is below its training config's
    ``train.success_threshold``: the floor of such a baseline sits at or near 0, so the gate could
    never fail its source, and its gaps are those of a policy that does not do the task."""
    threshold = _success_threshold(summary)
    success = float(summary.source.success.value)
    if not success >= threshold:  # NaN is refused too
        raise GateError(
            f"{summary.name}: source success {success:.0%} is below its training threshold {threshold:.0%} "
            f"(train.success_threshold of {summary.policy}); a policy that does not learn its task makes a "
            "baseline that can never fail: not written"
        )


def baseline(eval_dirs: list[Path], baselines_dir: Path) -> list[tuple[Path, Baseline]]:
    """Write ``<baselines_dir>/<experiment>.json`` from each evaluation; returns (path, baseline) pairs.
    Every evaluation is checked (:func:`check_baselinable`) before any baseline is written."""
    records = []
    for eval_dir in map(Path, eval_dirs):
        summary = read_evaluation_summary(eval_dir)
        check_baselinable(summary)
        records.append(make_baseline(summary, read_episodes(eval_dir)))
    written = []
    for record in records:
        path = baseline_path(baselines_dir, record.experiment)
        write_baseline(path, record)
        written.append((path, record))
    return written
