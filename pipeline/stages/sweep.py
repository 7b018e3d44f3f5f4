"""Sweep stage: a grid of training configurations (DR levels x seeds, and policy memory variants
with ``[sweep] memory``), each cell trained with the train stage and evaluated with the evaluate
stage into its own folder, then aggregated.

    OUT/cells/<level>-seed<seed>/policy/   train output
    OUT/cells/<level>-seed<seed>/eval/     evaluate output
    OUT/cells/<level>-seed<seed>/cell.json written last: the cell is finished (or failed, with its error)
    OUT/episodes.parquet                   every cell's episodes, with level and seed
    OUT/summary.json                       per level: gap to each target with CIs across seeds and
                                           episodes; per target: Pearson, Spearman (SRCC) and MMRV
                                           between source and target scores across the policies

With a memory axis the cells are ``<memory>-<level>-seed<seed>``, each trained with its variant as
``policy.memory``; the episodes carry a ``memory`` column, and the summary compares the variants
per target (and per level within each): target score and gap with crossed CIs, and the paired
difference from the reference variant (``none`` when listed), cell against the cell of the same
level and seed, episode against the same episode. Without it, everything is as before the axis.

Cells are resumable (a rerun skips finished cells and retries failed ones), run on a local process
pool or on Ray, and give identical results whichever executor ran them: each cell is seeded and
runs single-threaded.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import traceback
from pathlib import Path

import numpy as np
import pandas as pd
from tqdm import tqdm

from pipeline import metrics
from pipeline.artifacts import (
    SOURCE_DOMAIN,
    CellRecord,
    StageError,
    SweepSummary,
    atomic_output,
    read_cell,
    read_episodes,
    write_cell,
    write_sweep_aggregate,
)
from pipeline.artifacts.sweep import SWEEP_MEMORY_COLUMN
from pipeline.config import Config, sweep_memory
from pipeline.parallel import run_jobs
from randomization.distributions import resolve

EXECUTORS = ("process", "ray")


@dataclasses.dataclass(frozen=True)
class Cell:
    level: str | float
    seed: int
    memory: str | None = None
    """The policy memory variant; None: no memory axis (the config's own ``policy.memory``)."""

    @property
    def name(self) -> str:
        prefix = "" if self.memory is None else f"{self.memory}-"
        return f"{prefix}{self.level}-seed{self.seed}"


def grid(config: Config) -> list[Cell]:
    """The sweep's cells in grid order: memory variants (when the sweep has them), then levels, then
    seeds. ConfigError names a bad memory variant."""
    variants = sweep_memory(config) or [None]
    return [
        Cell(level, seed, memory) for memory in variants for level in config.sweep.levels for seed in config.sweep.seeds
    ]


def cell_config(config: Config, cell: Cell) -> Config:
    """The train config of one cell: the DR level (a preset, or a scale on the config's ranges), the
    seed and the memory variant (``policy.memory``)."""
    if isinstance(cell.level, str):
        randomization = resolve(cell.level)
    else:
        randomization = config.randomization.scaled(float(cell.level))
    train = config.train
    if config.sweep.iterations:
        train = dataclasses.replace(train, iterations=config.sweep.iterations)
    experiment = dataclasses.replace(config.experiment, seed=cell.seed)
    changes = {"experiment": experiment, "randomization": randomization, "train": train}
    if cell.memory is not None:
        changes["policy"] = dataclasses.replace(config.policy, memory=cell.memory)
    return dataclasses.replace(config, **changes)


def run_cell(config: Config, cell: Cell, cell_dir: Path) -> CellRecord:
    """Train and evaluate one cell into ``cell_dir`` (atomically); a failure is recorded, not raised."""
    import torch

    from pipeline.stages.evaluate import DEFAULT_TARGETS, evaluate
    from pipeline.stages.train import train

    torch.set_num_threads(1)  # the same arithmetic on any executor: identical results
    cell_dir = Path(cell_dir)
    shutil.rmtree(cell_dir, ignore_errors=True)  # a failed or interrupted earlier try
    names = {"cell": cell.name, "level": cell.level, "seed": cell.seed}
    if cell.memory is not None:
        names["memory"] = cell.memory
    with atomic_output(cell_dir) as tmp:
        try:
            trained = train(cell_config(config, cell), tmp / "policy", progress=False)
            targets = config.sweep.targets or DEFAULT_TARGETS
            evaluate(
                tmp / "policy",
                tmp / "eval",
                targets=targets,
                episodes=config.sweep.episodes,
                sweeps=config.sweep.robustness_episodes > 0,
                sweep_episodes=max(1, config.sweep.robustness_episodes),
                progress=False,
                workers=1,
            )
            record = CellRecord.from_dict({**names, "status": "ok", "train": trained})
        except Exception as exc:  # noqa: BLE001 (a failed cell must not stop the sweep)
            error = f"{type(exc).__name__}: {exc}"
            record = CellRecord.from_dict(
                {**names, "status": "failed", "error": error, "traceback": traceback.format_exc()}
            )
        write_cell(tmp, record)
    return record


def _finished(cell_dir: Path) -> CellRecord | None:
    record = read_cell(cell_dir, required=False)
    return record if record is not None and record.ok else None


def _execute(
    config: Config, cells: list[Cell], out: Path, executor: str, address: str | None, workers: int, progress: bool
):
    todo = [c for c in cells if _finished(out / "cells" / c.name) is None]
    bar = tqdm(total=len(cells), initial=len(cells) - len(todo), desc="sweep cells", unit="cell", disable=not progress)
    for record in _records(config, todo, out, executor, address, workers):
        bar.set_postfix(last=record.cell, status=record.status)
        bar.update(1)
    bar.close()


def _records(config: Config, todo: list[Cell], out: Path, executor: str, address: str | None, workers: int):
    """Run the cells on the chosen executor, yielding each cell's record as it finishes."""
    if not todo:
        return
    if executor == "ray":
        import ray

        if not ray.is_initialized():
            ray.init(address=address, include_dashboard=False, log_to_driver=False)
        remote = ray.remote(num_cpus=1)(run_cell)
        pending = [remote.remote(config, c, str(out / "cells" / c.name)) for c in todo]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            yield ray.get(done[0])
    else:
        for _, record in run_jobs(run_cell, [(config, c, out / "cells" / c.name) for c in todo], workers):
            yield record


def _crossed_scores(rows: pd.DataFrame, domain: str, index: str | list[str] = "seed") -> pd.DataFrame:
    """One domain's normalised scores as a (policy, episode) table: a row per policy (a seed, or
    the ``index`` columns that name one), a column per episode index (the same start for every
    policy: every cell is evaluated with the same seed)."""
    picked = rows[rows["domain"] == domain]
    return picked.pivot_table(index=index, columns="episode", values="normalised_score", aggfunc="mean")


def _aligned(*tables: pd.DataFrame) -> tuple[list[pd.DataFrame], int, int]:
    """The (policy, episode) tables cut to the policies every table has and the episodes every one
    of those policies has in every table; with the counts of both."""
    policies = tables[0].index
    for table in tables[1:]:
        policies = policies.intersection(table.index)
    tables = tuple(table.loc[policies] for table in tables)
    episodes = tables[0].columns[tables[0].notna().all()]
    for table in tables[1:]:
        episodes = episodes.intersection(table.columns[table.notna().all()])
    return [table[episodes] for table in tables], len(policies), len(episodes)


def _level_gap(rows: pd.DataFrame, target: str, index: str | list[str] = "seed") -> dict | None:
    """The gap of one level to one target over its seeds (its policies: ``index``) and the episodes
    every seed has in both domains, with the crossed-design CI (:func:`pipeline.metrics.crossed_gap`)."""
    (source, tgt), seeds, episodes = _aligned(
        _crossed_scores(rows, SOURCE_DOMAIN, index), _crossed_scores(rows, target, index)
    )
    if not seeds or not episodes:
        return None
    success = rows[rows["domain"] == target]["success"]
    return {
        "gap": metrics.crossed_gap(source.to_numpy(), tgt.to_numpy()).as_dict(),
        "seeds": seeds,
        "target_success": metrics.wilson_interval(int(success.sum()), len(success)).as_dict(),
        "episodes": episodes,
    }


MEMORY_POLICY = ["level", "seed"]
"""What names one policy of a memory variant: its cell's DR level and seed (the pairing key)."""


def memory_reference(variants: list[str]) -> str:
    """The variant the others are compared with: "none" when the sweep has it, else the first."""
    return "none" if "none" in variants else variants[0]


def _memory_gap(rows: pd.DataFrame, reference: pd.DataFrame | None, versus: str, target: str) -> dict | None:
    """One memory variant (``rows``: its cells' episodes, at one level or at all of them) in one
    target: its score and gap over its policies and episodes (crossed CIs), and, given the rows of
    the reference variant ``versus``, the differences paired by (level, seed) and episode."""
    scores = [_crossed_scores(rows, domain, MEMORY_POLICY) for domain in (SOURCE_DOMAIN, target)]
    (source, tgt), policies, episodes = _aligned(*scores)
    if not policies or not episodes:
        return None
    s, t = source.to_numpy(), tgt.to_numpy()
    success = rows[rows["domain"] == target]["success"]
    out = {
        "score": metrics.crossed_mean(t).as_dict(),
        "gap": metrics.crossed_gap(s, t).as_dict(),
        "policies": policies,
        "episodes": episodes,
        "target_success": metrics.wilson_interval(int(success.sum()), len(success)).as_dict(),
    }
    if reference is None:
        return out
    theirs = [_crossed_scores(reference, domain, MEMORY_POLICY) for domain in (SOURCE_DOMAIN, target)]
    (s, t, s_ref, t_ref), pairs, paired_episodes = _aligned(*scores, *theirs)
    if not pairs or not paired_episodes:
        return out
    s, t, s_ref, t_ref = (table.to_numpy() for table in (s, t, s_ref, t_ref))
    return {
        **out,
        "versus": versus,
        "score_difference": metrics.crossed_mean(t - t_ref).as_dict(),
        "gap_difference": metrics.crossed_gap(s - t, s_ref - t_ref).as_dict(),
        "paired_policies": pairs,
        "paired_episodes": paired_episodes,
    }


def _memory_gaps(rows: pd.DataFrame, reference: pd.DataFrame | None, versus: str, targets: list[str]) -> dict:
    gaps = {target: _memory_gap(rows, reference, versus, target) for target in targets}
    return {target: gap for target, gap in gaps.items() if gap is not None}


def _memory(table: pd.DataFrame, cells: list[Cell], targets: list[str], records: dict[str, CellRecord]) -> dict:
    """Per memory variant (in grid order): per target over every level, per level and target, and
    the variant's training time per iteration."""
    variants = list(dict.fromkeys(c.memory for c in cells))
    reference = memory_reference(variants)
    levels = list(dict.fromkeys(str(c.level) for c in cells))
    by_variant = {v: table[table[SWEEP_MEMORY_COLUMN] == v] for v in variants}
    out = {}
    for variant in variants:
        rows = by_variant[variant]
        theirs = None if variant == reference else by_variant[reference]
        per_level = {}
        for level in levels:
            mine = rows[rows["level"] == level]
            ref = None if theirs is None else theirs[theirs["level"] == level]
            per_level[level] = _memory_gaps(mine, ref, reference, targets)
        trained = [
            r.train
            for c in cells
            if c.memory == variant and (r := records.get(c.name)) is not None and r.ok and r.train
        ]
        per_iteration = [t.train_wall_time_s / t.iterations for t in trained if t.iterations]
        out[variant] = {
            "targets": _memory_gaps(rows, theirs, reference, targets),
            "levels": per_level,
            "cells": len(trained),
            "train_s_per_iteration": float(np.mean(per_iteration)) if per_iteration else None,
        }
    return {"memory_reference": reference, "memory": out}


CORRELATIONS = {"pearson": metrics.pearson, "spearman": metrics.spearman, "mmrv": metrics.mmrv}
"""The sim-to-target statistics of a sweep, in the order of its summary's correlation record."""


def _correlation(policies: pd.DataFrame, target: str, rng: np.random.Generator) -> dict:
    """Source against target mean score over the policies that have both, with bootstrap CIs over
    policies for SRCC, Pearson and MMRV."""
    both = policies[[SOURCE_DOMAIN, target]].dropna()
    s, t = both[SOURCE_DOMAIN].to_numpy(), both[target].to_numpy()
    intervals = {name: metrics.policy_bootstrap(s, t, f, rng) for name, f in CORRELATIONS.items()}
    return {
        "policies": len(s),
        **{name: est.value for name, est in intervals.items()},
        "source_scores": dict(zip(both.index, s.tolist(), strict=True)),
        "target_scores": dict(zip(both.index, t.tolist(), strict=True)),
        **{f"{name}_ci": est.as_dict() for name, est in intervals.items()},
    }


def analyse(table: pd.DataFrame, cells: list[Cell], seed: int = 0, records: list[CellRecord] | None = None) -> dict:
    """Per level and target: the gap with a CI across seeds and episodes (crossed: the same episodes
    for every seed); per target: how well source scores rank the sweep's policies as the target
    does (SRCC, Pearson, MMRV, each with a bootstrap CI over policies).

    With a memory axis (cells with a ``memory``; ``table`` with a ``memory`` column): a level's gap
    is over every variant's policies at it, and ``memory`` compares the variants (see
    :func:`_memory`; ``records``, the cells' records, give their training times)."""
    rng = np.random.default_rng(seed)
    if "parameter" in table:  # robustness-sweep points have their own curves, not gaps
        table = table[table["parameter"] == ""]
    has_memory = any(c.memory is not None for c in cells)
    index = [SWEEP_MEMORY_COLUMN, "seed"] if has_memory else "seed"
    targets = [d for d in table["domain"].unique() if d != SOURCE_DOMAIN]
    per_level = {}
    for level in dict.fromkeys(str(c.level) for c in cells):
        rows = table[table["level"] == level]
        gaps = {target: _level_gap(rows, target, index) for target in targets}
        per_level[level] = {target: gap for target, gap in gaps.items() if gap is not None}
    policies = table.groupby(["cell", "domain"])["normalised_score"].mean().unstack()
    out = {"levels": per_level, "correlation": {target: _correlation(policies, target, rng) for target in targets}}
    if has_memory:
        out |= _memory(table, cells, targets, {r.cell: r for r in records or ()})
    return out


def sweep(
    config: Config,
    out_dir: Path,
    executor: str = "process",
    address: str | None = None,
    workers: int | None = None,
    progress: bool = True,
) -> dict:
    if executor not in EXECUTORS:
        raise StageError(f"--executor must be one of {', '.join(EXECUTORS)}, got {executor!r}")
    if address is not None and executor != "ray":
        raise StageError("--address joins a Ray cluster: use it with --executor ray")
    out = Path(out_dir)
    cells = grid(config)
    out.mkdir(parents=True, exist_ok=True)
    workers = max(1, min(workers or os.cpu_count() or 1, len(cells)))
    _execute(config, cells, out, executor, address, workers, progress)

    table, records = _collect(out, cells)
    analysis = analyse(table, cells, records=records)
    summary = SweepSummary.from_dict(
        {"experiment": config.experiment.name, "cells": [r.to_dict() for r in records], **analysis}
    )
    write_sweep_aggregate(out, summary, table)
    return summary.to_file_dict()


def _collect(out: Path, cells: list[Cell]) -> tuple[pd.DataFrame, list[CellRecord]]:
    """Every finished cell's episodes (with its level, memory variant when the sweep has a memory
    axis, and training seed) and every cell's record (without its traceback; a cell that left none
    is ``missing``)."""
    frames, records = [], []
    for c in cells:
        record = read_cell(out / "cells" / c.name, required=False) or CellRecord(cell=c.name, status="missing")
        records.append(dataclasses.replace(record, traceback=None))
        if record.ok:
            episodes = read_episodes(out / "cells" / c.name / "eval")
            memory = {} if c.memory is None else {SWEEP_MEMORY_COLUMN: c.memory}
            frames.append(episodes.assign(cell=c.name, level=str(c.level), **memory, train_seed=c.seed))
    if not frames:
        raise StageError(f"every sweep cell failed; see {out}/cells/*/cell.json")
    table = pd.concat(frames, ignore_index=True).drop(columns="seed").rename(columns={"train_seed": "seed"})
    return table, records
