"""The sweep stage's files: ``cells/<cell>/cell.json`` per cell, and the aggregate ``summary.json``
and ``episodes.parquet`` of a sweep folder."""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING

from pipeline.artifacts.core import (
    BOOL,
    ESTIMATE,
    INT,
    NUMBER,
    STR,
    STR_OR_NUMBER,
    Choice,
    ListOf,
    MappingOf,
    Nested,
    Nullable,
    Record,
    key,
    read_record,
    read_table,
    record,
    write_record,
    write_table,
)
from pipeline.artifacts.evaluation import EPISODE_COLUMNS
from pipeline.artifacts.training import TrainSummary
from pipeline.metrics import Estimate

if TYPE_CHECKING:
    import pandas as pd

CELL_RECORD = "cell.json"
SWEEP_SUMMARY = "summary.json"
SWEEP_EPISODES = "episodes.parquet"
CELL_STATUSES = ("ok", "failed", "missing")

SWEEP_EPISODE_COLUMNS = (*(c for c in EPISODE_COLUMNS if c != "seed"), "cell", "level", "seed")
"""Columns of a sweep's ``episodes.parquet``: every finished cell's episodes with the cell's name,
its DR level (as text) and its training seed in ``seed`` (the evaluation seed is dropped)."""
SWEEP_MEMORY_COLUMN = "memory"
"""The extra column of a sweep with a memory axis (``[sweep] memory``): each cell's variant, after
``level``. A sweep without the axis has none."""


@record
class CellRecord(Record):
    """``cells/<cell>/cell.json``, written last: the cell finished (``ok``) or failed, with its error.
    A sweep summary lists the records without their tracebacks, and a cell that left no record as
    ``missing`` (its name and status only)."""

    cell: str = key(STR)
    """The cell's name, ``<level>-seed<seed>``, or ``<memory>-<level>-seed<seed>`` in a sweep with a
    memory axis."""
    level: str | float | None = key(STR_OR_NUMBER, optional=True)
    """The DR level: a preset name, or a scale on the config's ranges."""
    seed: int | None = key(INT, optional=True)
    """The training seed."""
    memory: str | None = key(STR, optional=True)
    """The policy memory variant the cell trained with (``policy.memory``); absent in a sweep
    without a memory axis."""
    status: str = key(Choice(CELL_STATUSES))
    """ok, failed or missing."""
    train: TrainSummary | None = key(Nested(TrainSummary), optional=True)
    """The cell's train summary (ok cells)."""
    error: str | None = key(STR, optional=True)
    """``<exception type>: <message>`` (failed cells)."""
    traceback: str | None = key(STR, optional=True)
    """The failure's traceback (failed cells, in cell.json only)."""
    train_hash: str | None = key(STR, optional=True)
    """Content hash of what the cell's policy depends on: its resolved config without the sweep's
    axes and evaluation keys, the code and package versions it ran on
    (:mod:`pipeline.stages.sweep_cells`); absent in older outputs."""
    inputs_hash: str | None = key(STR, optional=True)
    """Content hash of everything the cell's files depend on (``train_hash`` plus its evaluation
    settings): a rerun skips a finished cell whose hash still matches; absent in older outputs."""

    @property
    def ok(self) -> bool:
        return self.status == "ok"


@record
class LevelGap(Record):
    """One target at one DR level, over the level's seeds."""

    gap: Estimate = key(ESTIMATE)
    """Mean source minus target score over the level's seeds and episodes. Every cell is evaluated
    on the same episodes, so seeds and episodes are crossed random factors: the CI is the two-way
    random-effects interval with t quantiles for the few seeds (:func:`pipeline.metrics.crossed_gap`;
    NaN bounds with one seed). Outputs written before it resampled seeds, then episodes within each seed, which
    made intervals too narrow."""
    seeds: int = key(INT)
    """Seeds (policies) with paired episodes in this target."""
    target_success: Estimate = key(ESTIMATE)
    """Success rate in the target over every episode of the level, Wilson interval."""
    episodes: int | None = key(INT, optional=True)
    """Episodes every seed has in the source and this target, which the gap is taken over (absent in
    older outputs)."""


@record
class Correlation(Record):
    """How well source scores rank the sweep's policies as one target does."""

    policies: int = key(INT)
    """Policies (cells) with scores in both the source and this target."""
    pearson: float = key(NUMBER)
    """Pearson correlation of mean source and target scores (NaN with fewer than 2 policies or no spread)."""
    spearman: float = key(NUMBER)
    """Spearman rank correlation (SRCC)."""
    mmrv: float = key(NUMBER)
    """Mean maximum rank violation, in normalised score (0: the source ranks as the target does);
    ties as in SIMPLER's reference code (:func:`pipeline.metrics.mmrv`)."""
    source_scores: dict[str, float] = key(MappingOf(NUMBER))
    """Mean source score per cell."""
    target_scores: dict[str, float] = key(MappingOf(NUMBER))
    """Mean target score per cell."""
    pearson_ci: Estimate | None = key(ESTIMATE, optional=True)
    """Pearson with a percentile-bootstrap CI over policies (:func:`pipeline.metrics.policy_bootstrap`;
    NaN bounds with fewer than 3 policies). The CIs are absent in older outputs."""
    spearman_ci: Estimate | None = key(ESTIMATE, optional=True)
    """SRCC with its bootstrap CI over policies."""
    mmrv_ci: Estimate | None = key(ESTIMATE, optional=True)
    """MMRV with its bootstrap CI over policies."""


@record
class MemoryGap(Record):
    """One memory variant in one target, at one DR level or over every level of the sweep.

    Every cell is evaluated on the same episodes, so the variant's policies (its cells: a DR level
    and a seed) and the episodes are crossed random factors, as for :class:`LevelGap`: each interval
    is the two-way random-effects t interval of :func:`pipeline.metrics.crossed_mean` (NaN bounds
    with one policy). The comparison with the reference variant is paired twice over: cell against
    the cell of the same DR level and seed, episode against the same episode."""

    score: Estimate = key(ESTIMATE)
    """Mean normalised score in the target over the variant's policies and episodes."""
    gap: Estimate = key(ESTIMATE)
    """Mean source minus target score over the same policies and episodes."""
    policies: int = key(INT)
    """Policies (cells) with paired episodes in the source and this target."""
    episodes: int = key(INT)
    """Episodes every one of those policies has in the source and this target."""
    target_success: Estimate = key(ESTIMATE)
    """Success rate in the target over every episode of the variant's cells, Wilson interval."""
    versus: str | None = key(STR, optional=True)
    """The reference variant the differences are taken against (absent for the reference itself)."""
    score_difference: Estimate | None = key(ESTIMATE, optional=True)
    """Target score of this variant minus the reference's, paired by (DR level, seed) and episode;
    positive: memory raised the target score."""
    gap_difference: Estimate | None = key(ESTIMATE, optional=True)
    """Gap of this variant minus the reference's, paired as ``score_difference``; negative: memory
    narrowed the gap."""
    paired_policies: int | None = key(INT, optional=True)
    """(DR level, seed) pairs that both variants finished, which the differences are taken over."""
    paired_episodes: int | None = key(INT, optional=True)
    """Episodes all of those cells of both variants have in the source and this target."""


@record
class MemoryCurve(Record):
    """One memory variant along one robustness-sweep parameter (each point the parameter pushed
    alone over the nominal proxy profile), over every DR level of the sweep.

    Each point is a :class:`MemoryGap` in that point's world, its crossed CIs and its pairing with
    the reference variant (by DR level, seed and episode) as over the targets; its ``gap`` is taken
    from the curve's nominal point, not from the source: the nominal point minus this point, the
    loss along the curve (``gap_difference`` negative: memory loses less). A sweep point runs fewer
    episodes than the source, from another batch, so only points of one curve share episodes."""

    severities: tuple[float, ...] = key(ListOf(NUMBER))
    """The swept values with a point, in the robustness grid's order (the nominal value first)."""
    points: tuple[MemoryGap, ...] = key(ListOf(Nested(MemoryGap)))
    """One comparison per value of ``severities``."""


@record
class MemoryVariant(Record):
    """One policy memory variant of a sweep with a memory axis."""

    targets: dict[str, MemoryGap] = key(MappingOf(Nested(MemoryGap)))
    """Per target, over every DR level (the policies of every level, paired with the reference's
    by level and seed)."""
    levels: dict[str, dict[str, MemoryGap]] = key(MappingOf(MappingOf(Nested(MemoryGap))))
    """Per DR level (as text), per target."""
    cells: int = key(INT)
    """The variant's finished cells."""
    train_s_per_iteration: float | None = key(Nullable(NUMBER))
    """Mean training wall time per PPO iteration over those cells (null: none finished); cells share
    the machine with the sweep's other cells, so compare variants within one sweep."""
    curves: dict[str, MemoryCurve] | None = key(MappingOf(Nested(MemoryCurve)), optional=True)
    """Per robustness-sweep parameter the cells were evaluated along (latency and motor lag first,
    then the robustness grid's order; converged cells only): the variant along its curve. Absent
    in a sweep without robustness points (``[sweep] robustness_episodes = 0``) and in older outputs."""


@record
class LevelScore(Record):
    """One DR level in one target, absolute: over the level's converged cells (its policies) and
    the episodes every one of them has in the target."""

    score: Estimate = key(ESTIMATE)
    """Mean normalised target score, with the crossed policies x episodes t interval
    (:func:`pipeline.metrics.crossed_mean`; NaN bounds with one policy)."""
    success: Estimate = key(ESTIMATE)
    """Success rate in the target over every episode of those cells, Wilson interval."""
    policies: int = key(INT)
    """Converged cells with episodes in this target."""
    episodes: int = key(INT)
    """Episodes every one of them has in this target, which ``score`` is taken over."""


@record
class TargetAnswer(Record):
    """Which DR level to train with for one target: the level with the best target score, compared
    with the runner-up on the same evaluation episodes.

    The difference is paired twice over, as the memory comparison (:class:`MemoryGap`): cell against
    the cell of the same seed (and memory variant), episode against the same episode, and its CI is
    the crossed policies x episodes interval of the per-pair differences. Unconverged cells
    (``SweepSummary.unconverged``) are in none of it."""

    levels: dict[str, LevelScore] = key(MappingOf(Nested(LevelScore)))
    """Per DR level (as text, in grid order) with converged cells in this target."""
    recommended: str | None = key(Nullable(STR))
    """The level with the highest target score (null: no level has one)."""
    runner_up: str | None = key(Nullable(STR))
    """The level with the next highest score (null: fewer than two levels have one)."""
    difference: Estimate | None = key(Nullable(ESTIMATE))
    """Target score of ``recommended`` minus ``runner_up``'s, paired by seed and episode (null: no
    seed finished at both levels)."""
    paired_policies: int = key(INT)
    """Seeds (with a memory axis: memory variant and seed) finished at both levels."""
    paired_episodes: int = key(INT)
    """Episodes all of those cells have in this target, which ``difference`` is taken over."""
    better: bool = key(BOOL)
    """The difference's whole CI lies above 0: ``recommended`` beats ``runner_up``. False: no level
    is better (the CI covers 0, or there is no interval: one paired seed)."""
    versus_none: dict[str, Estimate] | None = key(MappingOf(ESTIMATE), optional=True)
    """Per DR level but ``none`` (grid order): its target score minus no randomisation's (the level
    ``"none"``), paired as ``difference``: does randomising pay in this target (Peng et al., 2018)?
    Absent when the sweep has no converged ``none`` cell."""

    def sentence(self, target: str) -> str:
        """The answer in one line: "medium beats low by +0.120 [+0.050, +0.190] in proxy-moderate",
        or why no level is better."""
        if self.recommended is None:
            return f"{target}: no level has a converged cell to compare"
        if self.runner_up is None:
            return f"{target}: {self.recommended} is the only level with converged cells: nothing to compare"
        if self.difference is None:
            return (
                f"{target}: {self.recommended} scores highest, but no seed finished at both {self.recommended} "
                f"and {self.runner_up}: no paired comparison"
            )
        d = self.difference
        if math.isfinite(d.low) and math.isfinite(d.high):
            numbers, why = f"{d.value:+.3f} [{d.low:+.3f}, {d.high:+.3f}]", "the interval covers 0"
        else:
            numbers, why = f"{d.value:+.3f}", "no interval: one paired seed"
        if self.better:
            return f"{self.recommended} beats {self.runner_up} by {numbers} in {target}"
        return (
            f"no level is better in {target}: {self.recommended} - {self.runner_up} {numbers} ({why}; "
            f"{self.paired_policies} cell pair(s) x {self.paired_episodes} episodes)"
        )


@record
class SweepSummary(Record):
    """``<sweep>/summary.json``."""

    SCHEMA_VERSION = 1

    experiment: str = key(STR)
    cells: tuple[CellRecord, ...] = key(ListOf(Nested(CellRecord)))
    """Every cell of the grid, in grid order, without tracebacks."""
    levels: dict[str, dict[str, LevelGap]] = key(MappingOf(MappingOf(Nested(LevelGap))))
    """Per DR level (as text), per target. With a memory axis, over every variant's policies at the
    level (each variant's own gaps are in ``memory``)."""
    correlation: dict[str, Correlation] = key(MappingOf(Nested(Correlation)))
    """Per target."""
    memory_reference: str | None = key(STR, optional=True)
    """With a memory axis: the variant the others are compared with ("none" when the sweep has it,
    else the first listed)."""
    memory: dict[str, MemoryVariant] | None = key(MappingOf(Nested(MemoryVariant)), optional=True)
    """With a memory axis: per variant, in ``[sweep] memory`` order."""
    answer: dict[str, TargetAnswer] | None = key(MappingOf(Nested(TargetAnswer)), optional=True)
    """Per target: the DR level to train with (:class:`TargetAnswer`), over converged cells only
    (absent in older outputs)."""
    unconverged: tuple[str, ...] | None = key(ListOf(STR), optional=True)
    """Cells trained with ``[train] stop_at_threshold`` whose source success did not reach the
    threshold within the budget (``train.converged`` false), in grid order: flagged, and left out of
    every comparison between levels (``levels``, ``answer``, ``memory``; the correlations keep them,
    as they rank policies, not levels). Absent in older outputs."""


def read_cell(cell_dir: Path, required: bool = True) -> CellRecord | None:
    return read_record(CellRecord, Path(cell_dir) / CELL_RECORD, required)


def write_cell(cell_dir: Path, cell: CellRecord) -> None:
    write_record(Path(cell_dir) / CELL_RECORD, cell, indent=2)


def read_sweep_summary(sweep_dir: Path) -> SweepSummary:
    return read_record(SweepSummary, Path(sweep_dir) / SWEEP_SUMMARY)


def read_sweep_episodes(sweep_dir: Path, required: bool = True) -> pd.DataFrame | None:
    return read_table(Path(sweep_dir) / SWEEP_EPISODES, SWEEP_EPISODE_COLUMNS, required)


def write_sweep_aggregate(sweep_dir: Path, summary: SweepSummary, episodes: pd.DataFrame) -> None:
    """The sweep's ``episodes.parquet`` then ``summary.json``, each replacing its predecessor in one
    rename: a rerun never leaves half of one."""
    write_table(Path(sweep_dir) / SWEEP_EPISODES, episodes, SWEEP_EPISODE_COLUMNS)
    write_record(Path(sweep_dir) / SWEEP_SUMMARY, summary, indent=2, default=str)
