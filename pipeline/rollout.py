"""Evaluation episodes: a fixed number per condition, one per environment (fast-failing
environments never contribute more episodes), paired across domains by seed. A policy with memory
starts afresh in every environment at the start and is reset in each environment whose episode
ends (policy_io.reset_memory), in every backend alike."""

from __future__ import annotations

import numpy as np

from pipeline.env import NO_LOOP_TERMS, StepResult, TaskEnv
from pipeline.policy_io import Policy, reset_memory
from pipeline.sim import Simulator
from pipeline.tasks import Task
from pipeline.tasks.base import LeggedSignals
from randomization import DomainRandomization
from randomization.profiles import LoopTerms

TERMINATIONS = ("success", "failure", "time_out", "diverged")
_EPISODE_FIELDS = {"return": np.float64, "length": np.int64, "success": bool, "diverged": bool, "failed": bool}
"""Per-episode results as each environment's first episode ends (``failed``: ended by the task or divergence)."""


def run_episodes(
    task: Task,
    sim: Simulator,
    randomization: DomainRandomization,
    seed: int,
    policy: Policy,
    loop: LoopTerms = NO_LOOP_TERMS,
    record: bool = False,
    slow_metrics: bool = False,
) -> dict[str, np.ndarray]:
    """One episode in each of sim.num_envs environments.

    Returns per episode: return, length, success, diverged, termination (one of TERMINATIONS),
    torque_saturation (fraction of control steps with an actuator at its limit), action_smoothness
    (mean |a_t - a_t-1|), and the episode mean of each of the task's ``metric_names`` (with
    ``slow_metrics``, also of its ``slow_metric_names``: evaluation only) as ``metric/<name>``; with ``record``, also start (JointState), joint_pos (T, N, J), actions
    (T, N, A) and reward (T, N), each at the state a step reached, and for a floating-base robot
    base_pos_w (T, N, 3) m, base_quat_wxyz (T, N, 4) (``BaseState``'s conventions), foot_force_n
    (T, N, F) N and foot_contact (T, N, F) bool (``FootContacts``, feet in ``robot.feet`` order).
    Steps past an episode's length belong to the next episode of that environment (it resets
    itself); cut them at ``length``.
    """
    env = TaskEnv(task, sim, randomization, seed, loop, slow_metrics)
    n = env.n
    out = {key: np.zeros(n, dtype=dtype) for key, dtype in _EPISODE_FIELDS.items()}
    names = (*task.metric_names, *(task.slow_metric_names if slow_metrics else ()))
    metrics = tuple(f"metric/{name}" for name in names)
    out |= {key: np.zeros(n) for key in metrics}
    saturated = np.zeros(n)
    smoothness = np.zeros(n)
    finished = np.zeros(n, dtype=bool)
    positions, actions, rewards, bases = [], [], [], []
    obs, _ = env.observe()
    reset_memory(policy)  # a new batch: nothing from an earlier run (a cached policy) carries over
    start = env.state
    previous = np.zeros((n, env.contract.num_actions))
    for _ in range(task.episode_steps):
        action = np.clip(policy(obs), -env.contract.action_clip, env.contract.action_clip)
        if record:
            actions.append(action.copy())
        result = env.step(action)
        reset_memory(policy, result.episodes["env"])  # these environments' next observation starts an episode
        live = ~finished
        saturated[live] += env.saturated[live].any(axis=1)
        smoothness[live] += np.abs(action - previous)[live].mean(axis=1)
        previous = action
        if record:
            positions.append(result.joint_pos)
            rewards.append(result.reward.copy())
            bases.append(_floating_base_record(result, env.legged))
        ids = result.episodes["env"]
        first = ~finished[ids]
        for key in ("return", "length", "success", "diverged", *metrics):
            out[key][ids[first]] = result.episodes[key][first]
        out["failed"][ids[first]] = result.terminated[ids[first]]
        finished[ids] = True
        if finished.all():
            break
        obs = result.obs
    length = np.maximum(out["length"], 1)
    out["torque_saturation"] = saturated / length
    out["action_smoothness"] = smoothness / length
    out["termination"] = termination_labels(out.pop("failed"), out["diverged"], out["success"])
    if record:
        out["start"] = start
        out["joint_pos"] = np.array(positions)
        out["actions"] = np.array(actions)
        out["reward"] = np.array(rewards)
        out |= {key: np.array([step[key] for step in bases]) for key in (bases[0] if bases else ())}
    return out


def _floating_base_record(result: StepResult, legged: LeggedSignals | None) -> dict[str, np.ndarray]:
    """A floating-base step's base pose and foot contacts for a recording ({} for a fixed base), at the
    state the step reached: ``result.base`` is a copy taken before finished envs reset, and a reset
    leaves ``env.legged`` (the step's contacts) alone."""
    if result.base is None:
        return {}
    out = {"base_pos_w": result.base.pos_w, "base_quat_wxyz": result.base.quat_wxyz}
    if legged is not None:
        contacts = legged.contacts
        out |= {"foot_force_n": contacts.normal_force_n.copy(), "foot_contact": contacts.in_contact.copy()}
    return out


def termination_labels(failed: np.ndarray, diverged: np.ndarray, success: np.ndarray) -> np.ndarray:
    """One of TERMINATIONS per episode: diverged beats failure beats success beats time_out."""
    return np.where(diverged, "diverged", np.where(failed, "failure", np.where(success, "success", "time_out")))


def zero_action_policy(num_actions: int) -> Policy:
    return lambda obs: np.zeros((obs.shape[0], num_actions))
