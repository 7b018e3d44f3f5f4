"""Evaluation episodes: a fixed number per condition, one per environment (fast-failing
environments never contribute more episodes), paired across domains by seed."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from pipeline.sim import Simulator
from pipeline.tasks import Task
from pipeline.train.env import TaskEnv
from randomization import DomainRandomization

Policy = Callable[[np.ndarray], np.ndarray]
"""(N, obs_dim) observations -> (N, A) actions."""

TERMINATIONS = ("success", "failure", "time_out", "diverged")


def run_episodes(
    task: Task,
    sim: Simulator,
    randomization: DomainRandomization,
    seed: int,
    policy: Policy,
    quantization: float = 0.0,
    jitter_substeps: int = 0,
    record: bool = False,
) -> dict[str, np.ndarray]:
    """One episode in each of sim.num_envs environments.

    Returns per episode: return, length, success, diverged, termination (one of TERMINATIONS),
    torque_saturation (fraction of control steps with an actuator at its limit), action_smoothness
    (mean |a_t - a_t-1|); with ``record``, also start (JointState), joint_pos (T, N, J), actions
    (T, N, A) and reward (T, N), each at the state a step reached. Steps past an episode's length
    belong to the next episode of that environment (it resets itself); cut them at ``length``.
    """
    env = TaskEnv(task, sim, randomization, seed, quantization, jitter_substeps)
    n = env.n
    out = {
        "return": np.zeros(n),
        "length": np.zeros(n, dtype=np.int64),
        "success": np.zeros(n, dtype=bool),
        "diverged": np.zeros(n, dtype=bool),
        "failed": np.zeros(n, dtype=bool),
    }
    saturated = np.zeros(n)
    smoothness = np.zeros(n)
    finished = np.zeros(n, dtype=bool)
    positions, actions, rewards = [], [], []
    obs, _ = env.observe()
    start = env.state
    previous = np.zeros((n, env.contract.num_actions))
    for _ in range(task.episode_steps):
        action = np.clip(policy(obs), -env.contract.action_clip, env.contract.action_clip)
        if record:
            actions.append(action.copy())
        result = env.step(action)
        live = ~finished
        saturated[live] += env.saturated[live].any(axis=1)
        smoothness[live] += np.abs(action - previous)[live].mean(axis=1)
        previous = action
        if record:
            positions.append(result.joint_pos)
            rewards.append(result.reward.copy())
        ids = result.episodes["env"]
        first = ~finished[ids]
        for key in ("return", "length", "success", "diverged"):
            out[key][ids[first]] = result.episodes[key][first]
        out["failed"][ids[first]] = result.terminated[ids[first]]
        finished[ids] = True
        if finished.all():
            break
        obs = result.obs
    length = np.maximum(out["length"], 1)
    out["torque_saturation"] = saturated / length
    out["action_smoothness"] = smoothness / length
    out["termination"] = np.where(
        out["diverged"], "diverged", np.where(out["failed"], "failure", np.where(out["success"], "success", "time_out"))
    )
    del out["failed"]
    if record:
        out["start"] = start
        out["joint_pos"] = np.array(positions)
        out["actions"] = np.array(actions)
        out["reward"] = np.array(rewards)
    return out


def zero_action_policy(num_actions: int) -> Policy:
    return lambda obs: np.zeros((obs.shape[0], num_actions))
