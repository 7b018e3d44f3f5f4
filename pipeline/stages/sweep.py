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

Cells are resumable and incremental: each cell.json records content hashes of the cell's inputs
(resolved config, code, robot files, package versions: :mod:`pipeline.stages.sweep_cells`), and a
rerun over the same OUT skips a finished cell whose hash matches, evaluates again (without training)
a cell whose evaluation settings alone changed, and reruns changed and failed cells. Cells run on a
local process pool or on Ray (a local instance, or a cluster with ``address``), and give identical
results whichever executor ran them: each cell is seeded and runs single-threaded. Wherever it
runs, a cell works in a temporary folder of its own and returns its files; the driver alone writes
``OUT/cells/<cell>/``, in one rename. The process pool takes the same path as Ray (one code path:
what the pool tests is what a cluster runs; the cost is pickling a few hundred kB per cell).
"""

from __future__ import annotations

import dataclasses
import logging
import os
import sys
import tempfile
import traceback
from collections import Counter
from pathlib import Path

import pandas as pd
from tqdm import tqdm

from pipeline.artifacts import (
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
from pipeline.artifacts.training import TrainSummary
from pipeline.config import Config, sweep_memory
from pipeline.parallel import run_jobs
from pipeline.sim import set_batch_threads
from pipeline.stages.sweep_analysis import analyse
from pipeline.stages.sweep_cells import cell_hashes, code_digest, pack, ray_runtime_env, unpack
from randomization.distributions import resolve

EXECUTORS = ("process", "ray")
log = logging.getLogger(__name__)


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


@dataclasses.dataclass(frozen=True)
class PackedCell:
    """A cell's outcome as it comes back from whichever process or node ran it."""

    record: CellRecord
    files: dict[str, bytes]
    """The cell folder's files but cell.json, ``{relative path: bytes}`` (none for a failed cell)."""


@dataclasses.dataclass(frozen=True)
class CellJob:
    """A cell to run, with the hashes its record will carry."""

    cell: Cell
    train_hash: str
    inputs_hash: str
    policy: dict[str, bytes] | None = None
    """Only the evaluation inputs changed: the cell's trained policy folder, packed, to evaluate again."""
    trained: TrainSummary | None = None
    """That policy's train summary (from the cell's record)."""


def run_cell(config: Config, cell: Cell, policy: dict[str, bytes] | None = None, threads: int = 0) -> PackedCell:
    """Train and evaluate one cell in a temporary folder of its own (on the machine that runs it) and
    return its files; given ``policy`` (a packed policy folder), evaluate that instead of training.
    ``threads``: this cell's share of the cores for MuJoCo's batch (0: all), where the config leaves
    ``env.threads`` at 0.
    A failure is recorded, not raised. Nothing is written outside the temporary folder, which is
    deleted: the driver writes the cell folder (``_write``)."""
    import torch

    from pipeline.stages.evaluate import DEFAULT_TARGETS, evaluate
    from pipeline.stages.train import train

    torch.set_num_threads(1)  # the same arithmetic on any executor: identical results
    set_batch_threads(threads)
    names = {"cell": cell.name, "level": cell.level, "seed": cell.seed}
    if cell.memory is not None:
        names["memory"] = cell.memory
    with tempfile.TemporaryDirectory(prefix=f"sweep-{cell.name}-") as folder:
        tmp = Path(folder)
        try:
            trained = None
            if policy is None:
                trained = train(cell_config(config, cell), tmp / "policy", progress=False)
            else:
                unpack(policy, tmp / "policy")
            evaluate(
                tmp / "policy",
                tmp / "eval",
                targets=config.sweep.targets or DEFAULT_TARGETS,
                episodes=config.sweep.episodes,
                sweeps=config.sweep.robustness_episodes > 0,
                sweep_episodes=max(1, config.sweep.robustness_episodes),
                progress=False,
                workers=1,
            )
            trained = {} if trained is None else {"train": trained}
            return PackedCell(CellRecord.from_dict({**names, "status": "ok", **trained}), pack(tmp))
        except Exception as exc:  # noqa: BLE001 (a failed cell must not stop the sweep)
            return PackedCell(_failure(names, exc, traceback.format_exc()), {})


def _failure(names: dict, exc: BaseException, trace: str) -> CellRecord:
    error = f"{type(exc).__name__}: {exc}"
    return CellRecord.from_dict({**names, "status": "failed", "error": error, "traceback": trace})


def _write(out: Path, job: CellJob, packed: PackedCell) -> CellRecord:
    """The cell folder ``OUT/cells/<cell>/``, written here on the driver in one rename (replacing a
    failed or out-of-date one only once the new one is complete), cell.json last."""
    record = dataclasses.replace(packed.record, train_hash=job.train_hash, inputs_hash=job.inputs_hash)
    if record.ok and job.trained is not None:
        record = dataclasses.replace(record, train=job.trained)
    with atomic_output(out / "cells" / job.cell.name, replace=True) as tmp:
        unpack(packed.files, tmp)
        write_cell(tmp, record)
    return record


def _plan(config: Config, cells: list[Cell], out: Path) -> tuple[list[CellJob], Counter]:
    """The cells to run, and why: ``new`` (no record), ``failed``, ``changed`` (their inputs hash
    differs, or an older record has none) or ``evaluation`` (only the evaluation inputs changed: the
    policy is evaluated again); the others, ``unchanged``, are skipped."""
    code = code_digest(config)
    jobs, why = [], Counter()
    for cell in cells:
        train_hash, inputs_hash = cell_hashes(cell_config(config, cell), code)
        cell_dir = out / "cells" / cell.name
        record = read_cell(cell_dir, required=False)
        job = CellJob(cell, train_hash, inputs_hash)
        if record is None or not record.ok:
            why["new" if record is None else "failed"] += 1
        elif record.inputs_hash == inputs_hash:
            why["unchanged"] += 1
            continue
        elif record.train_hash == train_hash and (cell_dir / "policy").is_dir():
            why["evaluation"] += 1
            job = dataclasses.replace(job, policy=pack(cell_dir / "policy"), trained=record.train)
        else:
            why["changed"] += 1
        jobs.append(job)
    return jobs, why


def _plan_line(why: Counter, total: int) -> str:
    changed = why["changed"] + why["evaluation"]
    line = f"sweep: {changed} of {total} cells changed"
    if why["evaluation"]:
        line += f" ({why['evaluation']} only in their evaluation: evaluated again, not retrained)"
    return f"{line}, {why['failed']} failed, {why['new']} not run yet; {why['unchanged']} unchanged (skipped)"


def _execute(
    config: Config, cells: list[Cell], out: Path, executor: str, address: str | None, workers: int, progress: bool
) -> None:
    jobs, why = _plan(config, cells, out)
    if progress:
        print(_plan_line(why, len(cells)), file=sys.stderr)
    bar = tqdm(total=len(cells), initial=len(cells) - len(jobs), desc="sweep cells", unit="cell", disable=not progress)
    for job, packed, node in _records(config, jobs, executor, address, workers):
        record = _write(out, job, packed)
        if node is not None:
            log.info("cell %s ran on Ray node %s", record.cell, node)
        bar.set_postfix(last=record.cell, status=record.status)
        bar.update(1)
    bar.close()


def _records(config: Config, jobs: list[CellJob], executor: str, address: str | None, workers: int):
    """Run the cells on the chosen executor, yielding ``(job, packed cell, Ray node id or None)`` as
    each finishes."""
    if not jobs:
        return
    if executor == "ray":
        yield from _ray_records(config, jobs, address)
        return
    threads = max(1, (os.cpu_count() or 1) // workers) if workers > 1 else 0
    calls = [(config, job.cell, job.policy, threads) for job in jobs]
    for k, packed in run_jobs(run_cell, calls, workers):
        yield jobs[k], packed, None


def _on_ray_node(config: Config, cell: Cell, policy: dict[str, bytes] | None) -> tuple[PackedCell, str, str]:
    """A cell on a Ray worker: its packed outcome, the node that ran it and where its code came from."""
    import ray

    import pipeline

    node = ray.get_runtime_context().get_node_id()
    return run_cell(config, cell, policy, threads=1), node, str(Path(pipeline.__file__).parent)  # num_cpus=1


def _ray_records(config: Config, jobs: list[CellJob], address: str | None):
    """The cells as Ray tasks, one CPU each, spread over the cluster's nodes. Connected here, the Ray
    job ships the repository's packages to every node (``ray_runtime_env``) and is closed at the end;
    a caller that started Ray itself chose its own runtime environment."""
    import ray

    started = not ray.is_initialized()
    if started:
        with tempfile.TemporaryDirectory(prefix="sweep-ray-") as empty:  # uploaded by ray.init
            env = ray_runtime_env(Path(empty))
            ray.init(address=address, include_dashboard=False, log_to_driver=False, runtime_env=env)
    try:
        remote = ray.remote(num_cpus=1, scheduling_strategy="SPREAD")(_on_ray_node)
        config_ref = ray.put(config)
        pending = {remote.remote(config_ref, job.cell, job.policy): job for job in jobs}
        while pending:
            (done,), _ = ray.wait(list(pending), num_returns=1)
            job = pending.pop(done)
            yield (job, *_ray_outcome(ray, done, job))
    finally:
        if started:
            ray.shutdown()


def _ray_outcome(ray, done, job: CellJob) -> tuple[PackedCell, str | None]:
    """A finished task's packed cell and node; a task Ray could not run (a node without a dependency,
    a dead worker) is a failed cell, like a cell that raised."""
    try:
        packed, node, code = ray.get(done)
    except ray.exceptions.RayError as exc:
        names = {"cell": job.cell.name, "level": job.cell.level, "seed": job.cell.seed}
        if job.cell.memory is not None:
            names["memory"] = job.cell.memory
        return PackedCell(_failure(names, exc, str(exc)), {}), None
    log.debug("cell %s: code from %s", job.cell.name, code)
    return packed, node


def sweep(
    config: Config,
    out_dir: Path,
    executor: str = "process",
    address: str | None = None,
    workers: int | None = None,
    progress: bool = True,
    analyse_only: bool = False,
) -> dict:
    """Run the grid's cells that are not finished with the same inputs (a rerun over an existing
    ``out_dir`` runs only what changed, see :mod:`pipeline.stages.sweep_cells`), then aggregate.
    ``analyse_only``: run no cell; summarise the finished ones as they are, whatever their hashes say
    (a new version of the analysis over old cells, which a code change would otherwise retrain)."""
    if executor not in EXECUTORS:
        raise StageError(f"--executor must be one of {', '.join(EXECUTORS)}, got {executor!r}")
    if address is not None and executor != "ray":
        raise StageError("--address joins a Ray cluster: use it with --executor ray")
    out = Path(out_dir)
    cells = grid(config)
    if analyse_only:
        if not (out / "cells").is_dir():
            raise StageError(f"--analyse-only: {out} holds no sweep cells (run the sweep first)")
    else:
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
