"""A domain-randomised, batched task environment over any Simulator (numpy, engine-neutral).

Each environment resamples its physical parameters, action latency and observation bias at every
reset, from an explicit RNG; a fixed world's loop terms (``randomization.profiles.LoopTerms``:
latency, control-period jitter, sensor noise, bias and quantisation) act on top. Observation
noise is drawn per step; pushes (random force impulses on a random link, held for one control
step) need a backend that applies link forces (MuJoCo).
Episodes that blow up (non-finite or exploding state) end as diverged failures and the run goes on.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.sim import JointState, Simulator
from pipeline.sim.base import actuator_demand
from pipeline.tasks import StepContext, Task
from randomization import PARAM_FIELDS, DomainRandomization
from randomization.profiles import LoopTerms

NO_LOOP_TERMS = LoopTerms()
MAX_JOINT_SPEED = 1e3
"""rad/s or m/s beyond which a state counts as diverged."""


@dataclass
class StepResult:
    obs: np.ndarray
    """(N, obs_dim) actor observation (noisy), after auto-reset for finished envs."""
    privileged: np.ndarray
    """(N, P) critic observation: noise-free observation + the true randomised parameters."""
    reward: np.ndarray
    terminated: np.ndarray
    """(N,) ended in failure or divergence (no bootstrapping)."""
    time_out: np.ndarray
    """(N,) reached the episode length (bootstrapped)."""
    episodes: dict[str, np.ndarray]
    """Statistics of the episodes that ended this step: return, length, success, diverged."""
    joint_pos: np.ndarray
    """(N, J) canonical joint positions this step reached, before finished envs were reset."""


class TaskEnv:
    """N episodes of one task in one simulator, auto-resetting."""

    def __init__(
        self,
        task: Task,
        sim: Simulator,
        randomization: DomainRandomization,
        seed: int,
        loop: LoopTerms = NO_LOOP_TERMS,
    ):
        """``randomization``: what each reset draws (physics through ``sim.set_params``, latency,
        noise and bias scales, pushes). ``loop``: a fixed world's control-loop terms (latency,
        jitter, noise, bias, quantisation), added on top of the draws; none by default."""
        self.task, self.sim, self.dr, self.loop = task, sim, randomization, loop
        self.robot = task.robot
        self.contract = task.contract()
        self.n = sim.num_envs
        # Separate streams, so that episodes pair across domains: the same seed gives the same
        # starts, goals and noise draws whatever the domain's parameters consume.
        world, start, noise, push = np.random.SeedSequence(seed).spawn(4)
        self.rng_world = np.random.default_rng(world)
        self.rng_start = np.random.default_rng(start)
        self.rng_noise = np.random.default_rng(noise)
        self.rng_push = np.random.default_rng(push)
        n, na = self.n, self.contract.num_actions
        self.max_latency = int(randomization.action_latency_steps.high) + int(loop.latency_steps)
        self._actions = np.zeros((n, self.max_latency + 1, na))
        self.latency = np.zeros(n, dtype=np.int64)
        self.obs_bias = np.zeros((n, self.contract.obs_dim))
        self.noise_scale = np.zeros(n)
        self.goal = np.zeros((n, task.goal_size))
        self.last_action = np.zeros((n, na))
        self.step_count = np.zeros(n, dtype=np.int64)
        self.episode_return = np.zeros(n)
        self.success_run = np.zeros(n, dtype=np.int64)
        """Consecutive steps in the success condition, ending at the current step."""
        self.succeeded = np.zeros(n, dtype=bool)
        self._pushes = randomization.push_probability.high > 0 and randomization.push_force_n.high > 0
        self.state = sim.state()
        self.reset(np.arange(n))

    # --- observations

    def _ctx(self) -> StepContext:
        return StepContext(self.state, self.goal, self.last_action)

    def observe(self) -> tuple[np.ndarray, np.ndarray]:
        ctx = self._ctx()
        resolution = self.loop.quantization
        if resolution > 0:
            measured = np.round(self.state.joint_pos / resolution) * resolution
            ctx = StepContext(JointState(measured, self.state.joint_vel), self.goal, self.last_action)
        terms = self.task.terms(ctx)
        clean = self.contract.assemble(terms)
        noise = self.rng_noise.standard_normal(clean.shape) * self.contract.noise_std() * self.noise_scale[:, None]
        noisy = self.contract.assemble(terms, noise + self.obs_bias)
        p = self.sim.params
        privileged = np.concatenate(
            [clean, *(getattr(p, f).reshape(self.n, -1) for f in PARAM_FIELDS), self.latency[:, None].astype(float)],
            axis=1,
        )
        return noisy, privileged

    # --- episodes

    def reset(self, ids: np.ndarray) -> None:
        if len(ids) == 0:
            return
        k, dr = len(ids), self.dr
        # Fixed draw order per stream: same seed, same episodes.
        self.sim.set_params(dr.sample_params(self.robot, k, self.rng_world), ids)
        loop = self.loop
        self.latency[ids] = dr.sample_latency(k, self.rng_world) + int(loop.latency_steps)
        self.noise_scale[ids] = dr.obs_noise_scale.sample(self.rng_world, k) + loop.noise_scale
        bias_scale = dr.obs_bias_scale.sample(self.rng_world, k) + loop.bias_scale
        signs = self.rng_noise.uniform(-1.0, 1.0, (k, self.contract.obs_dim))
        self.obs_bias[ids] = signs * bias_scale[:, None] * self.contract.noise_std()
        start, goal = self.task.sample_start(k, self.rng_start)
        self.sim.reset(start, ids)
        self.goal[ids] = goal
        self._actions[ids] = 0.0
        self.last_action[ids] = 0.0
        self.step_count[ids] = 0
        self.episode_return[ids] = 0.0
        self.success_run[ids] = 0
        self.succeeded[ids] = False
        self.state = self.sim.state()

    def _push(self) -> None:
        dr, n = self.dr, self.n
        forces = np.zeros((n, len(self.robot.link_names), 3))
        rng = self.rng_push
        hit = rng.uniform(size=n) < dr.push_probability.sample(rng, n)
        if hit.any():
            link = rng.integers(0, len(self.robot.link_names), size=n)
            direction = rng.standard_normal((n, 3))
            direction /= np.linalg.norm(direction, axis=1, keepdims=True)
            magnitude = dr.push_force_n.sample(rng, n)
            forces[hit, link[hit]] = direction[hit] * magnitude[hit, None]
        self.sim.apply_link_forces(forces)

    def _saturated(self, command: np.ndarray) -> np.ndarray:
        """(N, A) whether the actuator torque for this command, at the current state, is at its limit."""
        p = self.sim.params
        demand = actuator_demand(self.robot, p, command, self.state.joint_pos, self.state.joint_vel)
        return np.abs(demand) >= p.torque_limit(self.robot)

    def step(self, action: np.ndarray) -> StepResult:
        action = np.clip(np.asarray(action, dtype=np.float64), -self.contract.action_clip, self.contract.action_clip)
        # Latency: the command applied now is the action from `latency` control steps ago.
        self._actions = np.roll(self._actions, 1, axis=1)
        self._actions[:, 0] = action
        delayed = self._actions[np.arange(self.n), self.latency]
        if self._pushes:
            self._push()
        command = self.contract.command(delayed)
        self.saturated = self._saturated(command)
        substeps = self.robot.decimation
        jitter = self.loop.jitter_substeps
        if jitter:
            # One draw per control step for all environments: the batch steps them together.
            substeps = max(1, substeps + int(self.rng_push.integers(-jitter, jitter + 1)))
        self.sim.step(command, substeps)
        self.state = self.sim.state()
        diverged = ~np.all(np.isfinite(self.state.joint_pos), axis=1) | ~np.all(
            np.abs(self.state.joint_vel) < MAX_JOINT_SPEED, axis=1
        )
        if diverged.any():
            # Keep the numbers finite for the task functions; the episode ends below.
            self.state = JointState(
                np.nan_to_num(self.state.joint_pos, posinf=0.0, neginf=0.0) * ~diverged[:, None],
                np.nan_to_num(self.state.joint_vel, posinf=0.0, neginf=0.0) * ~diverged[:, None],
            )
        self.last_action = action
        ctx = self._ctx()
        reward = np.where(diverged, 0.0, self.task.reward(ctx, action))
        failed = self.task.failed(ctx) | diverged
        self.step_count += 1
        self.episode_return += reward
        inside = self.task.in_success(ctx) & ~failed
        self.success_run = np.where(inside, self.success_run + 1, 0)
        time_out = (self.step_count >= self.task.episode_steps) & ~failed
        if self.task.success_mode == "any":
            self.succeeded |= inside
            success = self.succeeded
        else:
            success = time_out & (self.success_run >= self.task.success_window_steps)
        done = failed | time_out
        ids = np.flatnonzero(done)
        reached = self.state.joint_pos.copy()
        episodes = {
            "env": ids,
            "return": self.episode_return[ids].copy(),
            "length": self.step_count[ids].copy(),
            "success": (success & ~failed)[ids].copy(),
            "diverged": diverged[ids].copy(),
        }
        self.reset(ids)
        obs, privileged = self.observe()
        return StepResult(obs, privileged, reward, failed, time_out, episodes, reached)
