"""Sweep stage: a grid of training configurations (DR levels x seeds), each cell trained with the
train stage and evaluated with the evaluate stage into its own folder, then aggregated.

    OUT/cells/<level>-seed<seed>/policy/   train output
    OUT/cells/<level>-seed<seed>/eval/     evaluate output
    OUT/cells/<level>-seed<seed>/cell.json written last: the cell is finished (or failed, with its error)
    OUT/episodes.parquet                   every cell's episodes, with level and seed
    OUT/summary.json                       per level: gap to each target with CIs across seeds and
                                           episodes; per target: Pearson, Spearman (SRCC) and MMRV
                                           between source and target scores across the policies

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
from pipeline.config import Config
from pipeline.parallel import run_jobs
from randomization.distributions import resolve

EXECUTORS = ("process", "ray")


@dataclasses.dataclass(frozen=True)
class Cell:
    level: str | float
    seed: int

    @property
    def name(self) -> str:
        return f"{self.level}-seed{self.seed}"


def cell_config(config: Config, cell: Cell) -> Config:
    """The train config of one cell: the DR level (a preset, or a scale on the config's ranges) and seed."""
    if isinstance(cell.level, str):
        randomization = resolve(cell.level)
    else:
        randomization = config.randomization.scaled(float(cell.level))
    train = config.train
    if config.sweep.iterations:
        train = dataclasses.replace(train, iterations=config.sweep.iterations)
    experiment = dataclasses.replace(config.experiment, seed=cell.seed)
    return dataclasses.replace(config, experiment=experiment, randomization=randomization, train=train)


def run_cell(config: Config, cell: Cell, cell_dir: Path) -> CellRecord:
    """Train and evaluate one cell into ``cell_dir`` (atomically); a failure is recorded, not raised."""
    import torch

    from pipeline.stages.evaluate import DEFAULT_TARGETS, evaluate
    from pipeline.stages.train import train

    torch.set_num_threads(1)  # the same arithmetic on any executor: identical results
    cell_dir = Path(cell_dir)
    shutil.rmtree(cell_dir, ignore_errors=True)  # a failed or interrupted earlier try
    names = {"cell": cell.name, "level": cell.level, "seed": cell.seed}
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


def _crossed_scores(rows: pd.DataFrame, domain: str) -> pd.DataFrame:
    """One domain's normalised scores as a (seed, episode) table: a row per policy, a column per
    episode index (the same start for every policy: every cell is evaluated with the same seed)."""
    picked = rows[rows["domain"] == domain]
    return picked.pivot_table(index="seed", columns="episode", values="normalised_score", aggfunc="mean")


def _level_gap(rows: pd.DataFrame, target: str) -> dict | None:
    """The gap of one level to one target over its seeds and the episodes every seed has in both
    domains, with the crossed-design CI (:func:`pipeline.metrics.crossed_gap`)."""
    source, tgt = _crossed_scores(rows, SOURCE_DOMAIN), _crossed_scores(rows, target)
    seeds = source.index.intersection(tgt.index)
    source, tgt = source.loc[seeds], tgt.loc[seeds]
    episodes = source.columns[source.notna().all()].intersection(tgt.columns[tgt.notna().all()])
    if not len(seeds) or not len(episodes):
        return None
    success = rows[rows["domain"] == target]["success"]
    return {
        "gap": metrics.crossed_gap(source[episodes].to_numpy(), tgt[episodes].to_numpy()).as_dict(),
        "seeds": len(seeds),
        "target_success": metrics.wilson_interval(int(success.sum()), len(success)).as_dict(),
        "episodes": len(episodes),
    }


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


def analyse(table: pd.DataFrame, cells: list[Cell], seed: int = 0) -> dict:
    """Per level and target: the gap with a CI across seeds and episodes (crossed: the same episodes
    for every seed); per target: how well source scores rank the sweep's policies as the target
    does (SRCC, Pearson, MMRV, each with a bootstrap CI over policies)."""
    rng = np.random.default_rng(seed)
    if "parameter" in table:  # robustness-sweep points have their own curves, not gaps
        table = table[table["parameter"] == ""]
    targets = [d for d in table["domain"].unique() if d != SOURCE_DOMAIN]
    per_level = {}
    for level in dict.fromkeys(str(c.level) for c in cells):
        rows = table[table["level"] == level]
        gaps = {target: _level_gap(rows, target) for target in targets}
        per_level[level] = {target: gap for target, gap in gaps.items() if gap is not None}
    policies = table.groupby(["cell", "domain"])["normalised_score"].mean().unstack()
    return {"levels": per_level, "correlation": {target: _correlation(policies, target, rng) for target in targets}}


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
    cells = [Cell(level, seed) for level in config.sweep.levels for seed in config.sweep.seeds]
    out.mkdir(parents=True, exist_ok=True)
    workers = max(1, min(workers or os.cpu_count() or 1, len(cells)))
    _execute(config, cells, out, executor, address, workers, progress)

    table, records = _collect(out, cells)
    summary = SweepSummary.from_dict(
        {"experiment": config.experiment.name, "cells": [r.to_dict() for r in records], **analyse(table, cells)}
    )
    write_sweep_aggregate(out, summary, table)
    return summary.to_file_dict()


def _collect(out: Path, cells: list[Cell]) -> tuple[pd.DataFrame, list[CellRecord]]:
    """Every finished cell's episodes (with its level and training seed) and every cell's record
    (without its traceback; a cell that left none is ``missing``)."""
    frames, records = [], []
    for c in cells:
        record = read_cell(out / "cells" / c.name, required=False) or CellRecord(cell=c.name, status="missing")
        records.append(dataclasses.replace(record, traceback=None))
        if record.ok:
            episodes = read_episodes(out / "cells" / c.name / "eval")
            frames.append(episodes.assign(cell=c.name, level=str(c.level), train_seed=c.seed))
    if not frames:
        raise StageError(f"every sweep cell failed; see {out}/cells/*/cell.json")
    table = pd.concat(frames, ignore_index=True).drop(columns="seed").rename(columns={"train_seed": "seed"})
    return table, records
