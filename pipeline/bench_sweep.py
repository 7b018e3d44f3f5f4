"""Benchmark (not a timed test): ``python -m pipeline.bench_sweep`` — does a second sweep worker pay?

Runs the same short sweep (cart-pole, 4 cells: DR levels none and low x seeds 1 and 2, ``--iterations``
PPO iterations, ``--episodes`` paired episodes in pybullet and proxy-mild, no robustness sweeps) on the
process pool and on a local Ray instance, with 1 and with 2 workers, each in a fresh Python process
into a fresh folder, and reports wall time, cells per minute and the 2-worker/1-worker throughput
ratio per executor (issue 15 asks for >= 1.8 on 2 cores). The wall time is the whole command's, as a
user sees it: interpreter start, imports, pool or Ray start, the cells, the aggregation. It also times
the per-process start-up a cell pays once: ``import pipeline.stages.sweep`` and the train and evaluate
stages' imports, each cold in a fresh process.

Each run also reports its CPU seconds (user + system of the command and of every process it started,
Ray's daemons and workers included, read from /proc) and the cores it used, CPU s / wall s. One
worker already uses more than one core on the process pool (its cells' MuJoCo batch gets a thread
per core; a Ray task gets one thread), and two workers cannot use more than the machine's cores (2,
the case issue 15 is about): the ratio's ceiling is cores / (cores used by one worker), reported
beside it with the strict bound cores x (one worker's wall s) / (two workers' CPU s). The Ray runs
start Ray as the sweep does, shipping the code (``ray_runtime_env``), on as many CPUs as workers.
``--repeat N`` alternates the 1- and 2-worker runs N times and keeps the fastest of each: a run on
cores shared with other work can take 20 % longer and as much more CPU time.
"""

from __future__ import annotations

import argparse
import ctypes
import dataclasses
import json
import os
import re
import resource
import subprocess
import sys
import tempfile
import threading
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
if executor == "ray":  # as the sweep starts Ray (shipping the code), on `workers` CPUs
    import ray, tempfile
    from pathlib import Path
    from pipeline.stages.sweep_cells import ray_runtime_env
    with tempfile.TemporaryDirectory(prefix="sweep-ray-") as empty:
        env = ray_runtime_env(Path(empty))
        ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False, runtime_env=env)
summary = sweep(load_config(config), out, executor=executor, workers=workers, progress=False)
assert all(c["status"] == "ok" for c in summary["cells"]), summary["cells"]
"""


PR_SET_CHILD_SUBREAPER = 36
SAMPLE_PERIOD_S = 0.25
"""How often a run's processes' CPU times are read: a process reaped by a parent other than this one
(a Ray worker by its raylet) loses at most its last period."""
ORPHANS_TIMEOUT_S = 60.0


def _adopt_orphans() -> bool:
    """Make this process the parent of its orphaned descendants (Linux): Ray's processes outlive the
    command that started them, and stay in this process's tree, measured and waited for."""
    try:
        return ctypes.CDLL(None, use_errno=True).prctl(PR_SET_CHILD_SUBREAPER, 1, 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def _process_table() -> dict[int, tuple[int, int, float]]:
    """``{pid: (parent pid, start time in ticks, user + system CPU s)}`` of every process (/proc)."""
    tick_s = 1 / os.sysconf("SC_CLK_TCK")
    table = {}
    for name in filter(str.isdigit, os.listdir("/proc")):
        try:
            stat = Path(f"/proc/{name}/stat").read_text()
        except OSError:  # gone since listdir
            continue
        fields = stat[stat.rfind(")") + 2 :].split()  # after "pid (comm) ": state, ppid, ...
        ppid, utime, stime, started = int(fields[1]), int(fields[11]), int(fields[12]), int(fields[19])
        table[int(name)] = (ppid, started, (utime + stime) * tick_s)
    return table


class _TreeCPU:
    """The CPU seconds of every process below this one, each as last read from /proc (RUSAGE_CHILDREN
    would miss Ray's workers: the raylet that starts them does not wait for them)."""

    def __init__(self) -> None:
        self._last: dict[tuple[int, int], float] = {}  # (pid, start time): CPU s when last read

    def sample(self) -> None:
        table = _process_table()
        children: dict[int, list[int]] = {}
        for pid, (ppid, _, _) in table.items():
            children.setdefault(ppid, []).append(pid)
        frontier = list(children.get(os.getpid(), []))
        while frontier:
            pid = frontier.pop()
            _, started, cpu = table[pid]
            self._last[(pid, started)] = cpu
            frontier.extend(children.get(pid, []))

    def reap_exited(self) -> bool:
        """Read, then wait for, this process's exited children (a zombie keeps its CPU times until it
        is waited for). False once it has no children left."""
        while True:
            try:
                exited = os.waitid(os.P_ALL, 0, os.WEXITED | os.WNOHANG | os.WNOWAIT)
            except ChildProcessError:
                return False
            if exited is None:
                return True
            self.sample()
            os.waitpid(exited.si_pid, 0)

    def seconds(self) -> float:
        return sum(self._last.values())


def _timed_cpu(command: list[str]) -> tuple[float, float]:
    """The command's wall seconds, and the CPU seconds of it and of every process it started (then
    waited for: a run's leftovers must not share the cores with the next run)."""
    tree, exited, ended = _TreeCPU(), threading.Event(), []

    def wait_without_reaping(pid: int) -> None:
        os.waitid(os.P_PID, pid, os.WEXITED | os.WNOWAIT)
        ended.append(time.perf_counter())
        exited.set()

    started = time.perf_counter()
    process = subprocess.Popen(command)
    threading.Thread(target=wait_without_reaping, args=(process.pid,), daemon=True).start()
    while not exited.wait(SAMPLE_PERIOD_S):
        tree.sample()
    wall = ended[0] - started
    tree.sample()  # the command, exited but not yet waited for, keeps its CPU times
    returncode = process.wait()
    deadline = time.monotonic() + ORPHANS_TIMEOUT_S
    while tree.reap_exited():
        if time.monotonic() > deadline:
            print(f"warning: a run left processes alive after {ORPHANS_TIMEOUT_S:.0f} s", file=sys.stderr)
            break
        tree.sample()
        time.sleep(SAMPLE_PERIOD_S)
    if returncode != 0:
        raise subprocess.CalledProcessError(returncode, command)
    return wall, tree.seconds()


def _timed(command: list[str]) -> float:
    return _timed_cpu(command)[0]


def startup_s() -> dict:
    """Cold imports, each in a fresh process (the interpreter's own start subtracted)."""
    bare = _timed([sys.executable, "-c", "pass"])
    imports = {
        "import pipeline.stages.sweep": "import pipeline.stages.sweep",
        "+ train and evaluate stages": "import pipeline.stages.sweep, pipeline.stages.train, pipeline.stages.evaluate",
    }
    return {name: round(_timed([sys.executable, "-c", code]) - bare, 2) for name, code in imports.items()}


def _one_run(executor: str, workers: int, config: Path, out: Path) -> dict:
    wall, cpu = _timed_cpu([sys.executable, "-c", ONE_RUN, executor, str(workers), str(config), str(out)])
    row = {"wall_s": round(wall, 1), "cpu_s": round(cpu, 1), "cores_used": round(cpu / wall, 2)}
    row["cells_per_min"] = round(4 * 60 / wall, 2)
    print(
        f"{executor:8} {workers} worker(s): {wall:6.1f} s, {row['cells_per_min']:5.2f} cells/min, "
        f"{cpu:6.1f} CPU s, {row['cores_used']:.2f} cores used",
        flush=True,
    )
    return row


def _fastest(rows: list[dict]) -> dict:
    """The fastest of repeated runs (the least disturbed by whatever else shares the cores), with
    every run's wall time."""
    return {**min(rows, key=lambda row: row["wall_s"]), "walls_s": [row["wall_s"] for row in rows]}


def _ratio(one: dict, two: dict, cores: int) -> dict:
    """The 2-worker/1-worker throughput ratio, its ceiling and its bound. Ceiling: two workers do the
    one worker's CPU seconds on at most ``cores`` cores, and one worker already used
    ``one["cores_used"]`` of them. Bound: the two workers' run needed at least its CPU seconds /
    ``cores`` of wall time (the ratio cannot exceed it; it exceeds the ceiling when the one-worker run
    spent more CPU seconds on the same cells)."""
    return {
        "ratio": round(one["wall_s"] / two["wall_s"], 2),
        "ceiling": round(cores / one["cores_used"], 2),
        "bound": round(cores * one["wall_s"] / two["cpu_s"], 2),
    }


def _cores_for_two(executor: str) -> int:
    """The cores two workers can use: the pool's split the machine's between them (MuJoCo threads),
    each Ray task holds one CPU of the 2 that Ray is given."""
    cores = os.cpu_count() or 1
    return cores if executor == "process" else min(2, cores)


def run(executors, iterations: int, episodes: int, repeat: int = 1) -> dict:
    adopted = _adopt_orphans()
    results = {"startup_s": startup_s(), "cpu_count": os.cpu_count(), "repeat": repeat, "runs": {}}
    if not adopted:
        print("warning: cannot adopt orphans: a Ray run's CPU s may miss its processes", file=sys.stderr)
    with tempfile.TemporaryDirectory(prefix="bench-sweep-") as tmp:
        config = _config(Path(tmp), iterations, episodes)
        for executor in executors:
            rows = {1: [], 2: []}
            for attempt in range(repeat):  # 1 and 2 workers alternate: both see the same disturbances
                for workers in rows:
                    out = Path(tmp) / f"{executor}-{workers}-{attempt}"  # fresh: a rerun would skip the cells
                    rows[workers].append(_one_run(executor, workers, config, out))
            for workers, tried in rows.items():
                results["runs"][f"{executor} x{workers}"] = _fastest(tried)
            one, two = (results["runs"][f"{executor} x{w}"] for w in rows)
            cores = _cores_for_two(executor)
            ratio = results["runs"][f"{executor} ratio"] = _ratio(one, two, cores)
            print(
                f"{executor:8} 2 workers / 1 worker throughput: {ratio['ratio']:.2f}x (fastest of {repeat}; "
                f"ceiling {ratio['ceiling']:.2f}x: {cores} cores / {one['cores_used']:.2f} used by 1 worker; "
                f"bound {ratio['bound']:.2f}x from the 2 workers' CPU s)",
                flush=True,
            )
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
    parser.add_argument("--repeat", type=int, default=1, help="runs per configuration, fastest kept (default 1)")
    parser.add_argument("--phases", action="store_true", help="only time one short cell's phases, twice")
    parser.add_argument("--json", type=Path, help="also write the figures here")
    args = parser.parse_args(argv)
    if args.phases:
        cell_phases()
        return 0
    results = run(args.executor, args.iterations, args.episodes, args.repeat)
    for name, seconds in results["startup_s"].items():
        print(f"start-up: {name}: {seconds:.2f} s (cold, fresh process)")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
