"""Evaluation episodes: a fixed number per condition, one per environment, never auto-reset
contamination (fast-failing environments do not contribute more episodes)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from pipeline.sim import Simulator
from pipeline.tasks import Task
from pipeline.train.env import TaskEnv
from randomization import DomainRandomization

Policy = Callable[[np.ndarray], np.ndarray]
"""(N, obs_dim) observations -> (N, A) actions."""


def run_episodes(
    task: Task, sim: Simulator, randomization: DomainRandomization, seed: int, policy: Policy
) -> dict[str, np.ndarray]:
    """One episode in each of sim.num_envs environments; per-episode return, length, success,
    diverged, and the normalised score is left to the caller (it needs the zero-action baseline)."""
    env = TaskEnv(task, sim, randomization, seed)
    n = env.n
    out = {
        "return": np.zeros(n),
        "length": np.zeros(n, dtype=np.int64),
        "success": np.zeros(n, dtype=bool),
        "diverged": np.zeros(n, dtype=bool),
    }
    finished = np.zeros(n, dtype=bool)
    obs, _ = env.observe()
    for _ in range(task.episode_steps):
        result = env.step(policy(obs))
        ids = result.episodes["env"]
        first = ~finished[ids]
        for key in out:
            out[key][ids[first]] = result.episodes[key][first]
        finished[ids] = True
        if finished.all():
            break
        obs = result.obs
    return out


def zero_action_policy(num_actions: int) -> Policy:
    return lambda obs: np.zeros((obs.shape[0], num_actions))


def normalised_score(returns: np.ndarray, zero_returns: np.ndarray, max_return: float) -> np.ndarray:
    """0 = the zero-action policy on the same episode, 1 = the per-step reward maximum throughout."""
    return (returns - zero_returns) / np.maximum(max_return - zero_returns, 1e-9)
