"""A task: reward, termination, success and observation terms, written once for a robot.

Tasks read the canonical state (``JointState``), never engine handles, so the same task definition
drives training in MuJoCo and evaluation in any backend.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from pipeline.policy_io import ObsTerm, PolicyContract
from pipeline.sim import JointState
from robots import Robot


@dataclass(frozen=True)
class StepContext:
    """What a task sees at a control step, for N environments."""

    state: JointState
    goal: np.ndarray
    """(N, G) per-episode goal (a reach target; empty for swing-up tasks)."""
    last_action: np.ndarray
    """(N, A) the previous policy action (normalised units)."""


class Task(ABC):
    name: str = ""
    robot_name: str = ""
    episode_length_s: float = 5.0
    success_window_s: float = 1.0
    """Length of the final window used by success_mode 'final'."""
    success_mode: str = "final"
    """'final': in the success condition for the whole final window (and never failed);
    'any': in the success condition at some step."""
    goal_size: int = 0
    encoder_term: str = ""
    """The observation term that is the joint-position reading (raw = q - offset, one value per
    joint, in canonical order), or '' for none. Its noise and bias are the encoder's error: the
    environment adds them to the joint positions before ``terms`` is called, so every term derived
    from joint positions (forward kinematics, say) sees the same error as the reading itself."""

    def __init__(self, robot: Robot):
        if robot.name != self.robot_name:
            raise ValueError(f"task '{self.name}' is written for robot '{self.robot_name}', not '{robot.name}'")
        self.robot = robot

    @property
    def episode_steps(self) -> int:
        return round(self.episode_length_s / self.robot.control_dt_s)

    @property
    def success_window_steps(self) -> int:
        return max(1, round(self.success_window_s / self.robot.control_dt_s))

    # --- definition

    @abstractmethod
    def observation_terms(self) -> tuple[ObsTerm, ...]: ...

    @abstractmethod
    def action_scale_offset(self) -> tuple[np.ndarray, np.ndarray]:
        """Per actuated joint: command = offset + scale * clip(action, -1, 1)."""

    @abstractmethod
    def sample_start(self, n: int, rng: np.random.Generator) -> tuple[JointState, np.ndarray]:
        """Initial states and goals for n episodes."""

    @abstractmethod
    def terms(self, ctx: StepContext) -> dict[str, np.ndarray]:
        """Raw observation terms, keyed by ObsTerm name."""

    @abstractmethod
    def reward(self, ctx: StepContext, action: np.ndarray) -> np.ndarray:
        """(N,) reward in [0, 1] for the transition into ctx.state under action."""

    def failed(self, ctx: StepContext) -> np.ndarray:
        """(N,) episodes that ended in failure (terminal, no bootstrapping)."""
        return np.zeros(ctx.state.num_envs, dtype=bool)

    @abstractmethod
    def in_success(self, ctx: StepContext) -> np.ndarray:
        """(N,) whether the success condition holds at this step."""

    # --- derived

    def contract(self) -> PolicyContract:
        scale, offset = self.action_scale_offset()
        r = self.robot
        return PolicyContract(
            robot=r.name,
            task=self.name,
            joint_names=r.joint_names,
            actuated=r.actuated,
            actuator_kind=r.actuator_kind,
            timestep_s=r.timestep_s,
            decimation=r.decimation,
            episode_steps=self.episode_steps,
            default_pose=r.default_pose,
            observation=self.observation_terms(),
            action_scale=tuple(float(v) for v in scale),
            action_offset=tuple(float(v) for v in offset),
            action_clip=1.0,
            target_limits=self.target_limits(),
        )

    def target_limits(self) -> tuple[tuple[float, float], ...]:
        """PD robots: the actuated joints' (lower, upper) position limits, which the contract clips
        targets to (a target past a limit only presses the joint into its end stop); () for torque
        robots."""
        r = self.robot
        if r.actuator_kind != "pd":
            return ()
        lower, upper = r.position_limits()
        return tuple((float(lower[k]), float(upper[k])) for k in r.actuated_index)


def term(name: str, scale, noise_std) -> ObsTerm:
    scale = tuple(float(v) for v in np.atleast_1d(scale))
    noise = tuple(float(v) for v in np.broadcast_to(np.atleast_1d(noise_std), (len(scale),)))
    return ObsTerm(name, len(scale), scale, noise)
