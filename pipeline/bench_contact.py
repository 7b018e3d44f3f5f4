"""Benchmark (not a timed test): legged robots with ground contact, ``make bench-contact``.

Measured in one run, on the same model and machine, so the figures are ratios:
1. MuJoCo: raw ``mujoco.batch`` stepping of the Go1 model (PD actuators, feet-only contacts) against
   the MuJoCo backend's ``step`` (the canonical interface: command checks, foot-friction fields)
   at the same batch size;
2. per-environment cost of one physics step, standing on four feet: the Pinocchio backend's rigid
   contact step against MuJoCo's (both single-threaded, per environment), target <= 3x;
3. wall time of 100 paired 10 s standing episodes in every target (MuJoCo, PyBullet, Pinocchio, the
   proxy at each profile), target <= 5 min in all on 2 cores. A standing controller (PD with the
   static feedforward) stands in for a policy until the locomotion task exists: the physics is what
   costs here, a 12-input MLP forward pass is microseconds.
"""

from __future__ import annotations

import argparse
import sys
import time

import mujoco
import mujoco.batch
import numpy as np

import robots
from pipeline.sim import make_simulator
from pipeline.sim.mjcf import build_model
from pipeline.sim.standing import stand_start, stand_targets
from randomization.profiles import PROFILES

TARGETS = ("mujoco", "pybullet", "pinocchio", "proxy-mild", "proxy-moderate", "proxy-severe")


def _simulator(target: str, robot, n: int, threads: int = 0):
    if target.startswith("proxy-"):
        return make_simulator("proxy", robot, n, PROFILES[target.removeprefix("proxy-")])
    return make_simulator(target, robot, n, threads=threads) if target == "mujoco" else make_simulator(target, robot, n)


def raw_vs_backend(robot, n: int, control_steps: int = 200) -> tuple[float, float]:
    """Physics steps per second: bare mujoco.batch with the same controls, then MujocoSimulator.step."""
    targets = np.tile(stand_targets(robot), (n, 1))
    sim = _simulator("mujoco", robot, n)
    sim.reset(stand_start(robot, n))
    start = time.perf_counter()
    for _ in range(control_steps):
        sim.step(targets)
    backend = n * control_steps * robot.decimation / (time.perf_counter() - start)
    model = build_model(robot)
    batch = mujoco.batch.Batch(model, n)
    # The same start: copy the backend's reset state into the bare batch.
    sim.reset(stand_start(robot, n))
    batch.bind("qpos")[:] = sim.batch.bind("qpos")
    ctrl = batch.bind("ctrl")
    batch.forward()
    start = time.perf_counter()
    for _ in range(control_steps):
        ctrl[:] = targets
        batch.step(nstep=robot.decimation)
    raw = n * control_steps * robot.decimation / (time.perf_counter() - start)
    sim.close()
    return raw, backend


def step_cost_us(target: str, robot, n: int = 16, control_steps: int = 50) -> float:
    """Microseconds per physics step per environment, standing (single-threaded MuJoCo)."""
    sim = _simulator(target, robot, n, threads=1)
    sim.reset(stand_start(robot, n))
    targets = np.tile(stand_targets(robot), (n, 1))
    start = time.perf_counter()
    for _ in range(control_steps):
        sim.step(targets)
    elapsed = time.perf_counter() - start
    sim.close()
    return 1e6 * elapsed / (n * control_steps * robot.decimation)


def episodes_wall_s(target: str, robot, episodes: int, duration_s: float) -> float:
    sim = _simulator(target, robot, episodes)
    rng = np.random.default_rng(0)
    start_state = stand_start(robot, episodes)
    sim.reset(start_state)
    targets = np.tile(stand_targets(robot), (episodes, 1))
    start = time.perf_counter()
    for _ in range(round(duration_s / robot.control_dt_s)):
        sim.step(targets + rng.uniform(-0.05, 0.05, targets.shape))
    elapsed = time.perf_counter() - start
    sim.close()
    return elapsed


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pipeline.bench_contact", description=__doc__.splitlines()[0])
    parser.add_argument("--robot", default="go1", help="a registered legged robot (default go1)")
    parser.add_argument("--envs", type=int, default=64, help="batch size of the MuJoCo comparison (default 64)")
    parser.add_argument("--episodes", type=int, default=100, help="paired episodes per target (default 100)")
    parser.add_argument("--duration", type=float, default=10.0, metavar="S", help="episode length (default 10 s)")
    args = parser.parse_args(argv)
    robot = robots.load(args.robot)
    raw, backend = raw_vs_backend(robot, args.envs)
    print(
        f"{robot.name}: mujoco.batch {raw:,.0f} physics steps/s, MujocoSimulator.step {backend:,.0f}/s: {backend / raw:.0%} of raw"
    )
    mujoco_us = step_cost_us("mujoco", robot)
    print(f"per environment and physics step, standing on {len(robot.feet)} feet: mujoco {mujoco_us:.1f} us")
    for target in ("pybullet", "pinocchio", "proxy-severe"):
        cost = step_cost_us(target, robot)
        print(f"  {target:<14} {cost:8.1f} us  {cost / mujoco_us:5.1f}x mujoco")
    total = 0.0
    for target in TARGETS:
        wall = episodes_wall_s(target, robot, args.episodes, args.duration)
        total += wall
        print(f"{args.episodes} x {args.duration:g} s episodes in {target:<14} {wall:7.1f} s")
    print(f"all targets: {total:.0f} s (target <= 300 s on 2 cores)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
