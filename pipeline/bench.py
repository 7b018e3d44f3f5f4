"""Benchmarks (not timed tests): ``python -m pipeline.bench train`` (``make bench-train``).

Per task, in one run: the raw ``mujoco.batch`` stepping rate of the same model and batch size;
environment stepping without learning (physics + observations + rewards + randomisation) as a
ratio of it; and training from scratch with the default config, reporting the training wall time
to the success threshold (evaluation time excluded) and end-to-end steps/s.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import mujoco
import mujoco.batch
import numpy as np

import robots
from pipeline.config import load_config
from pipeline.env import TaskEnv
from pipeline.sim import make_simulator
from pipeline.sim.mjcf import build_model
from pipeline.tasks import make_task

CONFIGS = Path(__file__).resolve().parent / "configs"
TARGETS = {"cartpole": (0.9, 60.0), "acrobot": (0.8, 300.0), "panda": (0.9, 300.0)}
"""Success rate and seconds to reach it, per experiment (the issue's targets on 2 cores)."""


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


def bench_train(names: list[str], out: Path | None) -> int:
    from pipeline.stages.train import train

    rows = []
    for name in names:
        config = load_config(CONFIGS / f"{name}.toml")
        robot = robots.load(config.experiment.robot)
        raw = raw_batch_rate(robot, config.env.num_envs)
        stepping = env_rate(config)
        tmp = Path(tempfile.mkdtemp()) / name
        try:
            summary = train(config, tmp, progress=True)
        finally:
            shutil.rmtree(tmp.parent, ignore_errors=True)
        threshold, budget = TARGETS.get(name, (config.train.success_threshold, float("nan")))
        rows.append(
            {
                "experiment": name,
                "num_envs": config.env.num_envs,
                "raw_batch_steps_per_s": raw,
                "env_steps_per_s": stepping,
                "env_over_raw": stepping / raw,
                "train_steps_per_s": summary["steps_per_s"] * robot.decimation,
                "train_wall_time_s": summary["train_wall_time_s"],
                "time_to_threshold_s": summary["time_to_threshold_s"],
                "final_success_rate": summary["success_rate"],
                "target_success": threshold,
                "target_time_s": budget,
            }
        )
    print(
        f"{'experiment':<10} {'raw batch':>12} {'env step':>12} {'ratio':>6} {'train':>12} {'to target':>10} {'final':>6}  target"
    )
    for r in rows:
        reach = "never" if r["time_to_threshold_s"] is None else f"{r['time_to_threshold_s']:.0f} s"
        print(
            f"{r['experiment']:<10} {r['raw_batch_steps_per_s']:>10.0f}/s {r['env_steps_per_s']:>10.0f}/s {r['env_over_raw']:>6.0%}"
            f" {r['train_steps_per_s']:>10.0f}/s {reach:>10} {r['final_success_rate']:>6.0%}"
            f"  {r['target_success']:.0%} in {r['target_time_s']:.0f} s"
        )
    print("(steps are physics steps; 'to target' is training wall time until a quick evaluation reached the target)")
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(rows, indent=2))
    return 0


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
    for name in robots.available():
        robot = robots.load(name)
        bare = bare_pinocchio_rate(robot)
        nominal, severe = proxy_rate(robot, PROFILES["nominal"]), proxy_rate(robot, PROFILES["severe"])
        print(
            f"{name:<10} {bare:>18.0f}/s {nominal:>13.0f}/s {nominal / bare:>6.0%} {severe:>12.0f}/s {severe / bare:>6.0%}"
        )
    print("(target: proxy >= 30 % of the bare loop; steps are internal physics steps)")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pipeline.bench", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="bench", required=True)
    p = sub.add_parser("train", help="training and stepping speed per task")
    p.add_argument("--experiments", nargs="+", default=list(TARGETS), help="experiments (pipeline/configs/NAME.toml)")
    p.add_argument("--json", type=Path, help="also write the rows as JSON")
    p = sub.add_parser("eval", help="paired-evaluation wall time and proxy step rate")
    p.add_argument("--policy", type=Path, required=True, help="a cartpole policy folder (make train)")
    p.add_argument("--episodes", type=int, default=100)
    args = parser.parse_args(argv)
    if args.bench == "eval":
        return bench_eval(args.policy, args.episodes)
    return bench_train(args.experiments, args.json)


if __name__ == "__main__":
    sys.exit(main())
