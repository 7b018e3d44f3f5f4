"""Benchmark (not a timed test): ``python -m pipeline.bench_sweep`` — does a second sweep worker pay?

Runs the same short sweep (cart-pole, 4 cells: DR levels none and low x seeds 1 and 2, ``--iterations``
PPO iterations, ``--episodes`` paired episodes in pybullet and proxy-mild, no robustness sweeps) on the
process pool and on a local Ray instance, with 1 and with 2 workers, each in a fresh Python process
into a fresh folder, and reports wall time, cells per minute and the 2-worker/1-worker throughput
ratio per executor (issue 15 asks for >= 1.8 on 2 cores). The wall time is the whole command's, as a
user sees it: interpreter start, imports, pool or Ray start, the cells, the aggregation. It also times
the per-process start-up a cell pays once: ``import pipeline.stages.sweep`` and the train and evaluate
stages' imports, each cold in a fresh process.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CONFIGS = Path(__file__).resolve().parent / "configs"
EXECUTORS = ("process", "ray")


def _config(folder: Path, iterations: int, episodes: int) -> Path:
    """The shipped cart-pole config with the benchmark's [sweep] section."""
    text = (CONFIGS / "cartpole.toml").read_text()
    text = re.sub(r"(?ms)^\[sweep\]\n.*?(?=^\[|\Z)", "", text)
    # A fixed amount of work per cell: every cell trains its --iterations (no stop at the threshold).
    text = text.replace("stop_at_threshold = true\n", "")
    sweep = (
        f'[sweep]\nlevels = ["none", "low"]\nseeds = [1, 2]\niterations = {iterations}\nepisodes = {episodes}\n'
        'robustness_episodes = 0\ntargets = ["pybullet", "proxy-mild"]\n'
    )
    path = folder / "bench-sweep.toml"
    path.write_text(text + "\n" + sweep)
    return path


ONE_RUN = """
import sys, time
executor, workers, config, out = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4]
from pipeline.config import load_config
from pipeline.stages.sweep import sweep
if executor == "ray":
    import ray
    ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
summary = sweep(load_config(config), out, executor=executor, workers=workers, progress=False)
assert all(c["status"] == "ok" for c in summary["cells"]), summary["cells"]
"""


def _timed(command: list[str]) -> float:
    started = time.perf_counter()
    subprocess.run(command, check=True)
    return time.perf_counter() - started


def startup_s() -> dict:
    """Cold imports, each in a fresh process (the interpreter's own start subtracted)."""
    bare = _timed([sys.executable, "-c", "pass"])
    imports = {
        "import pipeline.stages.sweep": "import pipeline.stages.sweep",
        "+ train and evaluate stages": "import pipeline.stages.sweep, pipeline.stages.train, pipeline.stages.evaluate",
    }
    return {name: round(_timed([sys.executable, "-c", code]) - bare, 2) for name, code in imports.items()}


def run(executors, iterations: int, episodes: int) -> dict:
    results = {"startup_s": startup_s(), "runs": {}}
    with tempfile.TemporaryDirectory(prefix="bench-sweep-") as tmp:
        config = _config(Path(tmp), iterations, episodes)
        for executor in executors:
            for workers in (1, 2):
                out = Path(tmp) / f"{executor}-{workers}"
                wall = _timed([sys.executable, "-c", ONE_RUN, executor, str(workers), str(config), str(out)])
                results["runs"][f"{executor} x{workers}"] = {
                    "wall_s": round(wall, 1),
                    "cells_per_min": round(4 * 60 / wall, 2),
                }
                print(f"{executor:8} {workers} worker(s): {wall:6.1f} s, {4 * 60 / wall:5.2f} cells/min", flush=True)
            one, two = (results["runs"][f"{executor} x{w}"]["wall_s"] for w in (1, 2))
            results["runs"][f"{executor} ratio"] = round(one / two, 2)
            print(f"{executor:8} 2 workers / 1 worker throughput: {one / two:.2f}x", flush=True)
    return results


PHASES = {
    "pipeline.stages.train": ("_set_up", "_export", "train"),
    "pipeline.stages.evaluate": ("interface_check", "run", "summarise", "write"),
}
"""The functions whose wall and CPU time ``--phases`` reports (train = set-up + PPO + export)."""


def _cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def _timer(module, name: str, phases: dict):
    inner = getattr(module, name)

    def timed(*args, **kwargs):
        wall, cpu = time.perf_counter(), _cpu_s()
        try:
            return inner(*args, **kwargs)
        finally:
            w, c = phases.get(name, (0.0, 0.0))
            phases[name] = (w + time.perf_counter() - wall, c + _cpu_s() - cpu)

    setattr(module, name, timed)  # this benchmark process only


def cell_phases() -> list[dict]:
    """Wall and CPU seconds per phase of two tiny cart-pole cells (32 environments, 2 iterations,
    3 episodes in pybullet and proxy-mild), run one after the other in this process."""
    import importlib

    from pipeline.config import SweepConfig, load_config
    from pipeline.stages import sweep as sweep_stage

    phases: dict = {}
    for module, names in PHASES.items():
        for name in names:
            _timer(importlib.import_module(module), name, phases)
    config = load_config(CONFIGS / "cartpole.toml")
    config = dataclasses.replace(
        config,
        env=dataclasses.replace(config.env, num_envs=32),
        ppo=dataclasses.replace(config.ppo, num_steps_per_env=8),
        train=dataclasses.replace(config.train, iterations=2, eval_episodes=8, eval_interval=0),
        sweep=SweepConfig(
            levels=["none", "low"],
            seeds=[1],
            iterations=2,
            episodes=3,
            robustness_episodes=0,
            targets=["pybullet", "proxy-mild"],
        ),
    )
    rows = []
    for cell in sweep_stage.grid(config):
        phases.clear()
        wall, cpu = time.perf_counter(), _cpu_s()
        packed = sweep_stage.run_cell(config, cell)
        row = {"cell": cell.name, "status": packed.record.status, "wall_s": time.perf_counter() - wall}
        row |= {"cpu_s": _cpu_s() - cpu, "packed_kB": sum(map(len, packed.files.values())) / 1e3}
        row |= {f"{k}_wall_cpu_s": [round(w, 2), round(c, 2)] for k, (w, c) in phases.items()}
        rows.append({k: round(v, 2) if isinstance(v, float) else v for k, v in row.items()})
        print(json.dumps(rows[-1]), flush=True)
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pipeline.bench_sweep", description=__doc__.splitlines()[0])
    parser.add_argument("--executor", choices=EXECUTORS, nargs="+", default=list(EXECUTORS))
    parser.add_argument("--iterations", type=int, default=10, help="PPO iterations per cell (default 10)")
    parser.add_argument("--episodes", type=int, default=10, help="paired episodes per target per cell (default 10)")
    parser.add_argument("--phases", action="store_true", help="only time one short cell's phases, twice")
    parser.add_argument("--json", type=Path, help="also write the figures here")
    args = parser.parse_args(argv)
    if args.phases:
        cell_phases()
        return 0
    results = run(args.executor, args.iterations, args.episodes)
    for name, seconds in results["startup_s"].items():
        print(f"start-up: {name}: {seconds:.2f} s (cold, fresh process)")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
