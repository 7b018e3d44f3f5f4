"""Train stage: rsl-rl PPO in a domain-randomised, batched MuJoCo simulator.

``train(config, out_dir, ...)`` writes a self-contained policy folder through a temporary folder
renamed at the end, so an interrupted run leaves nothing half written:

    policy.pt          TorchScript policy, observation normaliser inside (deterministic output)
    policy.onnx        the same policy in ONNX (input "obs")
    policy.json        the observation/action contract: all an evaluator needs
    checkpoint.pt      rsl-rl checkpoint (for --resume)
    train_log.parquet  one row per iteration
    tensorboard/       TensorBoard event files
    config.json        the resolved config
    manifest.json      git commit, package versions, seeds, command line
    summary.json       final deterministic evaluation in the training domain, timings
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import logging
import time
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from tqdm import tqdm

import robots
from pipeline.artifacts import StageError, atomic_output, write_manifest
from pipeline.config import Config
from pipeline.metrics import normalised_score
from pipeline.rollout import run_episodes, zero_action_policy
from pipeline.sim import make_simulator
from pipeline.tasks import make_task
from pipeline.train.env import TaskEnv
from randomization.distributions import resolve

EVAL_SEED_OFFSET = 10_000
"""Evaluation episodes use seed + this, so they never coincide with training episodes."""
QUICK_EVAL_EPISODES = 64


def _seed_everything(seed: int) -> None:
    torch.manual_seed(seed)
    # Same config, same seed, same machine: bit-identical weights.
    torch.use_deterministic_algorithms(True)


@contextlib.contextmanager
def _quiet_onnx_exporter():
    """torch.onnx warns about every torchvision operator it cannot register; we use none."""
    log = logging.getLogger("torch.onnx")
    level = log.level
    log.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)  # torch's own pytree deprecation, inside export
            yield
    finally:
        log.setLevel(level)


def _jit_policy(path: Path):
    model = torch.jit.load(str(path))
    model.eval()

    def act(obs: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return model(torch.as_tensor(obs, dtype=torch.float32)).numpy().astype(np.float64)

    return act


def evaluate_in_training_domain(config: Config, policy, episodes: int) -> dict:
    """Deterministic policy, ``episodes`` paired episodes (the same starts for the policy and for
    the zero-action baseline that defines score 0), training DR, a fixed evaluation seed."""
    robot = robots.load(config.experiment.robot)
    task = make_task(config.experiment.task, robot)
    dr = resolve(config.randomization.preset, config.randomization.ranges)
    seed = config.experiment.seed + EVAL_SEED_OFFSET
    results = run_episodes(task, make_simulator("mujoco", robot, episodes), dr, seed, policy)
    zero = run_episodes(
        task, make_simulator("mujoco", robot, episodes), dr, seed, zero_action_policy(len(robot.actuated))
    )
    score = normalised_score(results["return"], zero["return"], float(task.episode_steps))
    return {
        "success_rate": float(np.mean(results["success"])),
        "mean_normalised_score": float(np.mean(score)),
        "mean_return": float(np.mean(results["return"])),
        "zero_action_mean_return": float(np.mean(zero["return"])),
        "diverged": int(np.sum(results["diverged"])),
        "episodes": episodes,
    }


def train(
    config: Config,
    out_dir: Path,
    iterations: int | None = None,
    device: str | None = None,
    resume: bool = False,
    progress: bool = True,
) -> dict:
    """Train a policy and write its folder to ``out_dir``; returns the summary."""
    from rsl_rl.runners import OnPolicyRunner

    from pipeline.train.rsl_rl_adapter import RslRlVecEnv, runner_config

    out_dir = Path(out_dir)
    iterations = iterations if iterations is not None else config.train.iterations
    device = device or config.train.device
    if iterations <= 0:
        raise StageError(f"--iterations must be positive, got {iterations}")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise StageError("--device cuda: no CUDA device is available on this machine")
    checkpoint = out_dir / "checkpoint.pt"
    if resume and not checkpoint.is_file():
        raise StageError(f"--resume: {checkpoint} does not exist")
    if out_dir.exists() and not resume:
        raise StageError(f"{out_dir} already exists; choose another --out, delete it, or pass --resume")

    seed = config.experiment.seed
    _seed_everything(seed)
    robot = robots.load(config.experiment.robot)
    task = make_task(config.experiment.task, robot)
    dr = resolve(config.randomization.preset, config.randomization.ranges)
    sim = make_simulator("mujoco", robot, config.env.num_envs)
    env = TaskEnv(task, sim, dr, seed)
    venv = RslRlVecEnv(env, device)
    with contextlib.redirect_stdout(io.StringIO()):  # rsl-rl prints the model architecture
        runner = OnPolicyRunner(venv, runner_config(config), log_dir=None, device=device)
    start_iteration = 0
    previous_log = None
    if resume:
        runner.load(str(checkpoint), map_location=device)
        start_iteration = runner.current_learning_iteration
        log_path = out_dir / "train_log.parquet"
        previous_log = pd.read_parquet(log_path) if log_path.is_file() else None

    from torch.utils.tensorboard import SummaryWriter

    with atomic_output(out_dir, replace=resume) as tmp:
        writer = SummaryWriter(log_dir=str(tmp / "tensorboard"), purge_step=start_iteration)
        rows = []
        steps_per_iteration = config.env.num_envs * config.ppo.num_steps_per_env
        train_time = 0.0
        time_to_threshold = None
        bar = tqdm(
            range(start_iteration, start_iteration + iterations),
            desc=f"train {config.experiment.name}",
            disable=not progress,
            unit="it",
        )
        for it in bar:
            t0 = time.perf_counter()
            runner.learn(1)
            # rsl-rl leaves current_learning_iteration at the last finished one; learn(1) in a
            # loop must advance it, or iterations (and resumed runs) would repeat numbers.
            runner.current_learning_iteration = it + 1
            elapsed = time.perf_counter() - t0
            train_time += elapsed
            finished = venv.finished
            venv.finished = []
            returns = np.concatenate([e["return"] for e in finished]) if finished else np.array([])
            success = np.concatenate([e["success"] for e in finished]) if finished else np.array([])
            row = {
                "iteration": it,
                "mean_episode_return": float(returns.mean()) if returns.size else float("nan"),
                "episode_success_rate": float(success.mean()) if success.size else float("nan"),
                "episodes": int(returns.size),
                "action_std": float(runner.alg.get_policy().output_std.detach().mean()),
                "learning_rate": float(runner.alg.learning_rate),
                "iteration_time_s": elapsed,
                "steps_per_s": steps_per_iteration / elapsed,
                "wall_time_s": train_time,
            }
            quick = config.train.eval_interval and ((it + 1 - start_iteration) % config.train.eval_interval == 0)
            if quick and time_to_threshold is None:
                jit_path = tmp / "policy.pt"
                runner.export_policy_to_jit(str(tmp), "policy.pt")
                row["eval_success_rate"] = evaluate_in_training_domain(
                    config, _jit_policy(jit_path), QUICK_EVAL_EPISODES
                )["success_rate"]
                if row["eval_success_rate"] >= config.train.success_threshold:
                    time_to_threshold = train_time
            rows.append(row)
            for key, value in row.items():
                if key not in ("iteration",) and np.isfinite(value):
                    writer.add_scalar(f"train/{key}", value, it)
            bar.set_postfix(
                reward=f"{row['mean_episode_return']:.1f}",
                success=f"{row['episode_success_rate']:.2f}",
                steps_s=f"{row['steps_per_s']:.0f}",
            )
        writer.close()

        runner.save(str(tmp / "checkpoint.pt"))
        runner.export_policy_to_jit(str(tmp), "policy.pt")
        with _quiet_onnx_exporter():
            runner.export_policy_to_onnx(str(tmp), "policy.onnx")
        task.contract().save(tmp / "policy.json")
        log = pd.DataFrame(rows)
        if previous_log is not None:
            log = pd.concat([previous_log, log], ignore_index=True)
        log.to_parquet(tmp / "train_log.parquet")
        (tmp / "config.json").write_text(json.dumps(dataclasses.asdict(config), indent=2))
        evaluation = evaluate_in_training_domain(config, _jit_policy(tmp / "policy.pt"), config.train.eval_episodes)
        summary = {
            **evaluation,
            "iterations": start_iteration + iterations,
            "train_wall_time_s": train_time
            + (float(previous_log["iteration_time_s"].sum()) if previous_log is not None else 0.0),
            "steps_per_s": steps_per_iteration * iterations / train_time,
            "env_steps": steps_per_iteration * (start_iteration + iterations),
            "time_to_threshold_s": time_to_threshold,
            "success_threshold": config.train.success_threshold,
        }
        (tmp / "summary.json").write_text(json.dumps(summary, indent=2))
        write_manifest(
            tmp, seeds={"experiment": seed, "evaluation": seed + EVAL_SEED_OFFSET}, config=dataclasses.asdict(config)
        )
    return summary
