"""Benchmarks (not timed tests): ``python -m pipeline.bench train`` (``make bench-train``),
``python -m pipeline.bench eval`` and ``python -m pipeline.bench memory``.

Per task, in one run: the raw ``mujoco.batch`` stepping rate of the same model and batch size;
environment stepping without learning (physics + observations + rewards + randomisation) as a
ratio of it; and training from scratch with the default config once per seed (``--seeds``, 1-10 by
default: a recipe must work for nine seeds in ten, issue 15), each stopping at the success threshold,
reporting per seed the training wall time to it (evaluation time excluded), the final success and
end-to-end steps/s, and per task how many seeds reached the issue's target within its time.

``memory``: per policy memory (none, history-K, gru, lstm), the training time per PPO iteration and
the evaluation wall time of the same episodes (same seed, same starts, every environment driven
for a full episode's control steps, memory reset at each episode boundary) in MuJoCo, PyBullet and
the nominal proxy, as a ratio of the memoryless policy's (issue 18: within 2x).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import mujoco
import mujoco.batch
import numpy as np
import pandas as pd

import robots
from pipeline.config import load_config
from pipeline.env import TaskEnv
from pipeline.sim import make_simulator
from pipeline.sim.mjcf import build_model
from pipeline.tasks import make_task

CONFIGS = Path(__file__).resolve().parent / "configs"
TARGETS = {"cartpole": (0.9, 60.0), "acrobot": (0.8, 300.0), "panda": (0.9, 300.0), "go1": (0.8, 1200.0)}
"""Success rate and seconds to reach it, per experiment (the issues' targets on 2 cores)."""


def raw_batch_rate(robot, num_envs: int, seconds: float = 3.0) -> float:
    """Physics steps per second of a bare mujoco.batch.Batch with random controls."""
    model = build_model(robot)
    batch = mujoco.batch.Batch(model, num_envs)
    ctrl = batch.bind("ctrl")
    rng = np.random.default_rng(0)
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        ctrl[:] = rng.uniform(-1, 1, ctrl.shape)
        batch.step(nstep=robot.decimation)
        steps += robot.decimation
    return steps * num_envs / (time.perf_counter() - start)


def env_rate(config, seconds: float = 3.0) -> float:
    """Physics steps per second through TaskEnv.step with random actions (no learning)."""
    robot = robots.load(config.experiment.robot)
    env = TaskEnv(
        make_task(config.experiment.task, robot),
        make_simulator("mujoco", robot, config.env.num_envs),
        config.randomization,
        seed=0,
    )
    rng = np.random.default_rng(0)
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        env.step(rng.uniform(-1, 1, (env.n, env.contract.num_actions)))
        steps += robot.decimation
    return steps * env.n / (time.perf_counter() - start)


def _train_seed(config, seed: int) -> dict:
    """Train ``config`` from scratch at ``seed`` until its quick evaluation reaches the success
    threshold (``stop_at_threshold``) or its iterations run out; the train summary."""
    from pipeline.stages.train import train

    config = dataclasses.replace(
        config,
        experiment=dataclasses.replace(config.experiment, seed=seed),
        train=dataclasses.replace(config.train, stop_at_threshold=bool(config.train.eval_interval)),
    )
    tmp = Path(tempfile.mkdtemp()) / config.experiment.name
    try:
        return train(config, tmp, progress=True)
    finally:
        shutil.rmtree(tmp.parent, ignore_errors=True)


def bench_train(names: list[str], seeds: list[int], out: Path | None) -> int:
    """Per experiment: the raw batch and environment stepping rates once, then one training per
    seed; the rows (one per seed) and, per experiment, how many seeds reached the issue's target."""
    rows = []
    for name in names:
        config = load_config(CONFIGS / f"{name}.toml")
        robot = robots.load(config.experiment.robot)
        raw = raw_batch_rate(robot, config.env.num_envs)
        stepping = env_rate(config)
        threshold, budget = TARGETS.get(name, (config.train.success_threshold, float("nan")))
        for seed in seeds:
            summary = _train_seed(config, seed)
            reached = summary["time_to_threshold_s"]
            rows.append(
                {
                    "experiment": name,
                    "seed": seed,
                    "num_envs": config.env.num_envs,
                    "raw_batch_steps_per_s": raw,
                    "env_steps_per_s": stepping,
                    "env_over_raw": stepping / raw,
                    "train_steps_per_s": summary["steps_per_s"] * robot.decimation,
                    # Of training's wall time, the share spent stepping the environment (at the rate
                    # measured without learning); the rest is PPO's updates and inference.
                    "simulation_share": summary["steps_per_s"] * robot.decimation / stepping,
                    "iterations": summary.get("iterations"),
                    "train_wall_time_s": summary["train_wall_time_s"],
                    "time_to_threshold_s": reached,
                    "final_success_rate": summary["success_rate"],
                    "target_success": threshold,
                    "target_time_s": budget,
                    "within_target": reached is not None and reached <= budget,
                }
            )
    _print_train(rows)
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(rows, indent=2))
    return 0


def _print_train(rows: list[dict]) -> None:
    print(
        f"{'experiment':<10} {'seed':>4} {'raw batch':>12} {'env step':>12} {'ratio':>6} {'train':>12} {'to target':>10} {'final':>6} {'sim':>5}  target"
    )
    for r in rows:
        reach = "never" if r["time_to_threshold_s"] is None else f"{r['time_to_threshold_s']:.0f} s"
        print(
            f"{r['experiment']:<10} {r['seed']:>4} {r['raw_batch_steps_per_s']:>10.0f}/s {r['env_steps_per_s']:>10.0f}/s {r['env_over_raw']:>6.0%}"
            f" {r['train_steps_per_s']:>10.0f}/s {reach:>10} {r['final_success_rate']:>6.0%} {r['simulation_share']:>5.0%}"
            f"  {r['target_success']:.0%} in {r['target_time_s']:.0f} s"
        )
    for name in dict.fromkeys(r["experiment"] for r in rows):
        mine = [r for r in rows if r["experiment"] == name]
        times = sorted(r["time_to_threshold_s"] for r in mine if r["time_to_threshold_s"] is not None)
        finals = sorted(r["final_success_rate"] for r in mine)
        spread = f"; to target median {np.median(times):.0f} s, max {times[-1]:.0f} s" if times else ""
        print(
            f"{name}: {sum(r['within_target'] for r in mine)} of {len(mine)} seeds reached"
            f" {mine[0]['target_success']:.0%} within {mine[0]['target_time_s']:.0f} s{spread};"
            f" final success min {finals[0]:.0%}, median {np.median(finals):.0%}"
        )
    print(
        "(steps are physics steps; 'to target' is training wall time until a quick evaluation reached the target,"
        " training stopping there; 'sim' is the share of training wall time spent stepping the environment,"
        " the rest is learning)"
    )


def bare_pinocchio_rate(robot, seconds: float = 2.0) -> float:
    """Steps per second of a bare Python loop of pin.aba + pin.integrate on the robot."""
    import pinocchio as pin

    model = pin.buildModelFromXML(robot.urdf.physics_urdf)
    data = model.createData()
    q, v, tau, h = pin.neutral(model), np.zeros(model.nv), np.zeros(model.nv), robot.timestep_s
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        for _ in range(1000):
            a = pin.aba(model, data, q, v, tau)
            v = v + h * a
            q = pin.integrate(model, q, v * h)
        steps += 1000
    return steps / (time.perf_counter() - start)


def proxy_rate(robot, profile, num_envs: int = 20, control_steps: int = 200) -> float:
    """Internal physics steps per second of the proxy at a profile (one environment's worth)."""
    from pipeline.sim import JointState

    sim = make_simulator("proxy", robot, num_envs, profile)
    sim.reset(JointState(np.tile(robot.default_pose, (num_envs, 1)), np.zeros((num_envs, robot.n_joints))))
    idx = robot.actuated_index
    command = (
        np.tile(np.array(robot.default_pose)[idx], (num_envs, 1))
        if robot.actuator_kind == "pd"
        else np.zeros((num_envs, len(idx)))
    )
    rng = np.random.default_rng(0)
    start = time.perf_counter()
    for _ in range(control_steps):
        sim.step(command + rng.uniform(-0.1, 0.1, command.shape))
    elapsed = time.perf_counter() - start
    return num_envs * control_steps * robot.decimation * sim.refine / elapsed


def bench_eval(policy: Path, episodes: int) -> int:
    from pipeline.stages.evaluate import evaluate
    from randomization.profiles import PROFILES

    tmp = Path(tempfile.mkdtemp()) / "eval"
    start = time.perf_counter()
    try:
        evaluate(policy, tmp, episodes=episodes, sweeps=False, progress=True)
    finally:
        shutil.rmtree(tmp.parent, ignore_errors=True)
    wall = time.perf_counter() - start
    print(f"{episodes} paired episodes x 7 domains ({policy}): {wall:.1f} s wall (target <= 60 s)")
    print(
        f"{'robot':<10} {'bare aba+integrate':>20} {'proxy nominal':>15} {'ratio':>6} {'proxy severe':>14} {'ratio':>6}"
    )
    # Fixed-base robots: the bare loop has no contacts (legged robots: make bench-contact).
    for name in (n for n in robots.available() if not robots.load(n).floating_base):
        robot = robots.load(name)
        bare = bare_pinocchio_rate(robot)
        nominal, severe = proxy_rate(robot, PROFILES["nominal"]), proxy_rate(robot, PROFILES["severe"])
        print(
            f"{name:<10} {bare:>18.0f}/s {nominal:>13.0f}/s {nominal / bare:>6.0%} {severe:>12.0f}/s {severe / bare:>6.0%}"
        )
    print("(target: proxy >= 30 % of the bare loop; steps are internal physics steps)")
    return 0


def _drive(policy, task, sim, steps: int, seed: int = 0) -> tuple[float, float]:
    """(wall s, of which in the policy s) of ``steps`` control steps of every environment."""
    from pipeline.policy_io import reset_memory
    from randomization import resolve

    env = TaskEnv(task, sim, resolve("none"), seed)
    obs, _ = env.observe()
    reset_memory(policy)
    in_policy, start = 0.0, time.perf_counter()
    for _ in range(steps):
        t0 = time.perf_counter()
        action = policy(obs)
        in_policy += time.perf_counter() - t0
        result = env.step(action)
        t0 = time.perf_counter()
        reset_memory(policy, result.episodes["env"])
        in_policy += time.perf_counter() - t0
        obs = result.obs
    return time.perf_counter() - start, in_policy


def bench_memory(name: str, variants: list[str], iterations: int, episodes: int, repeats: int, out: Path | None) -> int:
    """Training time per iteration and evaluation wall time per memory variant (see the docstring)."""
    import dataclasses

    import torch

    from pipeline.config import with_memory
    from pipeline.policy_io import PolicyContract, load_torchscript
    from pipeline.stages.train import train
    from randomization.profiles import PROFILES

    base = load_config(CONFIGS / f"{name}.toml")
    base = dataclasses.replace(base, train=dataclasses.replace(base.train, eval_interval=0, eval_episodes=8))
    robot = robots.load(base.experiment.robot)
    task = make_task(base.experiment.task, robot)
    backends = {"mujoco": None, "pybullet": None, "proxy": PROFILES["nominal"]}
    rows, root = [], Path(tempfile.mkdtemp())
    threads = torch.get_num_threads()
    try:
        for spec in variants:
            folder = root / spec
            train(with_memory(base, spec), folder, iterations=iterations, progress=False)
            log = pd.read_parquet(folder / "train_log.parquet")
            rows.append(
                {
                    "memory": spec,
                    "iteration_s_median": float(log["iteration_time_s"].iloc[1:].median()),
                    "train_steps_per_s": float(log["steps_per_s"].iloc[1:].median()),
                }
            )
        torch.set_num_threads(1)  # as the evaluator's workers run: one process per core
        for spec, row in zip(variants, rows, strict=True):
            contract = PolicyContract.load(root / spec / "policy.json")
            for backend, profile in backends.items():
                walls, policy_s = [], []
                for _ in range(repeats):
                    policy = load_torchscript(root / spec / "policy.pt", contract)
                    sim = make_simulator(backend, robot, episodes, profile)
                    try:
                        wall, inside = _drive(policy, task, sim, task.episode_steps)
                    finally:
                        sim.close()
                    walls.append(wall)
                    policy_s.append(inside)
                row[f"eval_{backend}_s"] = float(np.min(walls))
                row[f"policy_{backend}_s"] = float(np.min(policy_s))
    finally:
        torch.set_num_threads(threads)
        shutil.rmtree(root, ignore_errors=True)
    ref = rows[0]
    print(
        f"{name}: {base.env.num_envs} envs x {base.ppo.num_steps_per_env} steps per iteration, {iterations} iterations; "
        f"evaluation: {episodes} episodes x {task.episode_steps} control steps per backend, best of {repeats}"
    )
    head = "".join(f" {b + ' eval':>16} {'x':>5}" for b in backends)
    print(f"{'memory':<11} {'s/iteration':>12} {'x':>5} {'steps/s':>9}{head}   (policy share of eval)")
    for r in rows:
        cells = "".join(f" {r[f'eval_{b}_s']:>14.2f} s {r[f'eval_{b}_s'] / ref[f'eval_{b}_s']:>5.2f}" for b in backends)
        share = ", ".join(f"{r[f'policy_{b}_s'] / r[f'eval_{b}_s']:.0%}" for b in backends)
        print(
            f"{r['memory']:<11} {r['iteration_s_median']:>10.3f} s {r['iteration_s_median'] / ref['iteration_s_median']:>5.2f}"
            f" {r['train_steps_per_s']:>9.0f}{cells}   ({share})"
        )
    print(f"(x: ratio to {ref['memory']}; issue 18 asks evaluation within 2x of the memoryless policy)")
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(rows, indent=2))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pipeline.bench", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="bench", required=True)
    p = sub.add_parser("train", help="training and stepping speed per task")
    p.add_argument("--experiments", nargs="+", default=list(TARGETS), help="experiments (pipeline/configs/NAME.toml)")
    p.add_argument(
        "--seeds", nargs="+", type=int, default=list(range(1, 11)), help="training seeds per experiment (default 1-10)"
    )
    p.add_argument("--json", type=Path, help="also write the rows as JSON")
    p = sub.add_parser("eval", help="paired-evaluation wall time and proxy step rate")
    p.add_argument("--policy", type=Path, required=True, help="a cartpole policy folder (make train)")
    p.add_argument("--episodes", type=int, default=100)
    p = sub.add_parser("memory", help="training s/iteration and evaluation wall time per policy memory")
    p.add_argument("--experiment", default="cartpole", help="experiment (pipeline/configs/NAME.toml)")
    p.add_argument(
        "--variants", nargs="+", default=["none", "history-8", "gru", "lstm"], help="memories; first is the reference"
    )
    p.add_argument("--iterations", type=int, default=6, help="PPO iterations per variant (the first is not timed)")
    p.add_argument("--episodes", type=int, default=100, help="evaluation episodes per backend")
    p.add_argument("--repeats", type=int, default=3, help="evaluation repeats (the best is reported)")
    p.add_argument("--json", type=Path, help="also write the rows as JSON")
    args = parser.parse_args(argv)
    if args.bench == "eval":
        return bench_eval(args.policy, args.episodes)
    if args.bench == "memory":
        return bench_memory(args.experiment, args.variants, args.iterations, args.episodes, args.repeats, args.json)
    return bench_train(args.experiments, args.seeds, args.json)


if __name__ == "__main__":
    sys.exit(main())
