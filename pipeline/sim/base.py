"""The one Simulator interface. Engine-specific code lives behind it, in one module per engine.

Every call is batched over N environments. State crosses the interface only as ``JointState``,
ordered by ``robot.joint_names`` — never as a raw engine vector (Pinocchio's continuous joints
are (cos, sin) pairs, PyBullet and MuJoCo order joints by their own traversal).

Command semantics, the same in every backend:
- torque robots: the command is the actuated joints' torque, clamped to the torque limit,
  held for ``n_substeps`` physics steps;
- PD robots: the command is the actuated joints' position target, held for ``n_substeps``
  physics steps, with tau = clamp(kp (target - q) - kd qd) computed at every physics step.

Integration, the same scheme in MuJoCo and Pinocchio so that open-loop rollouts agree step for step:
semi-implicit Euler (v += h a; q = integrate(q, h v)) with joint damping implicit ((M + h D) a = f,
MuJoCo's eulerdamp), Coulomb friction resolved on the next step's velocity (a joint sticks when
friction can stop it within the step), actuator forces explicit at every physics step. PyBullet
integrates damping explicitly (its own scheme; no implicit option): a genuine simulator
difference, covered by looser PyBullet tolerances in parity. ``forward_dynamics`` returns the
continuous-time acceleration M^-1 (tau - bias - D v + friction) in every backend.

Joint position limits (the URDF's) hold in every backend's ``step``, each engine's own way: MuJoCo
a soft constraint (``mjcf.py`` states its softness), PyBullet a joint-limit constraint corrected
by ERP, Pinocchio (and the proxy) a rigid, inelastic stop resolved within the step. Parity's limit
rollout compares them; ``forward_dynamics`` is meant for states inside the limits.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from randomization import PARAM_FIELDS, ParamBatch, ParamError
from robots import Robot


@dataclass(frozen=True)
class JointState:
    """Canonical state of N fixed-base robots, columns in ``robot.joint_names`` order.

    A floating base would add base_pos_w (N, 3), base_quat_wxyz (N, 4), base_lin_vel_w (N, 3) and
    base_ang_vel_b (N, 3) beside these; joint columns stay as they are.
    """

    joint_pos: np.ndarray
    """(N, J) rad or m. Continuous joints are unwrapped angles."""
    joint_vel: np.ndarray
    """(N, J) rad/s or m/s."""

    @property
    def num_envs(self) -> int:
        return self.joint_pos.shape[0]

    def take(self, ids: np.ndarray) -> JointState:
        return JointState(self.joint_pos[ids], self.joint_vel[ids])


class UnsupportedParamError(ParamError):
    """A backend was asked for a parameter it cannot express."""


class Simulator(ABC):
    """N environments of one robot in one engine."""

    name: str = ""
    supported_params: frozenset[str] = frozenset(PARAM_FIELDS)
    """Parameters this backend can express; others raise UnsupportedParamError naming them."""

    def __init__(self, robot: Robot, num_envs: int):
        if num_envs < 1:
            raise ValueError("num_envs must be at least 1")
        self.robot = robot
        self.num_envs = num_envs
        self.params = ParamBatch.nominal(robot, num_envs)

    # --- the interface

    @abstractmethod
    def reset(self, state: JointState, env_ids: np.ndarray | None = None) -> None:
        """Set the joint state of the chosen environments (all by default)."""

    @abstractmethod
    def step(self, command: np.ndarray, n_substeps: int | np.ndarray | None = None) -> None:
        """Hold ``command`` (N, A) for n_substeps physics steps (default: robot.decimation): one
        count for every environment, or (N,) counts, one per environment (control-period jitter)."""

    @abstractmethod
    def state(self) -> JointState:
        """The current canonical state of all environments (a copy)."""

    @abstractmethod
    def forward_dynamics(self, state: JointState, joint_torque: np.ndarray) -> np.ndarray:
        """Joint accelerations (N, J) at ``state`` under raw joint torques (N, J) plus the passive
        forces (damping, friction) of the current parameters; actuators are bypassed."""

    @abstractmethod
    def _apply_params(self, params: ParamBatch, env_ids: np.ndarray) -> None:
        """Write the resolved parameters of ``env_ids`` into the engine."""

    def apply_link_forces(self, forces_n: np.ndarray) -> None:
        """Hold world-frame forces (N, L, 3) at the COM of ``robot.link_names`` for the next
        ``step`` (pushes); zeros clear them. Backends that cannot raise UnsupportedParamError."""
        raise UnsupportedParamError(f"the {self.name} backend cannot apply external link forces")

    def close(self) -> None:  # noqa: B027 (an optional hook: only PyBullet holds a resource)
        """Release engine resources."""

    # --- shared behaviour

    def set_params(self, params: ParamBatch, env_ids: np.ndarray | None = None) -> None:
        """Apply parameters relative to nominal (never compounding) to the chosen environments."""
        ids = self._ids(env_ids)
        if params.num_envs != len(ids):
            raise ValueError(f"params hold {params.num_envs} environments, env_ids {len(ids)}")
        unsupported = [name for name in params.non_nominal() if name not in self.supported_params]
        if unsupported:
            raise UnsupportedParamError(f"the {self.name} backend cannot express {', '.join(unsupported)}")
        params.validate(self.robot)
        self._apply_params(params, ids)
        for name in PARAM_FIELDS:
            getattr(self.params, name)[ids] = getattr(params, name)

    def _ids(self, env_ids: np.ndarray | None) -> np.ndarray:
        if env_ids is None:
            return np.arange(self.num_envs)
        ids = np.asarray(env_ids, dtype=np.int64).reshape(-1)
        if ids.size and (ids.min() < 0 or ids.max() >= self.num_envs):
            raise IndexError(f"env_ids out of range for {self.num_envs} environments")
        return ids

    def _check_command(self, command: np.ndarray) -> np.ndarray:
        command = np.asarray(command, dtype=np.float64)
        expected = (self.num_envs, len(self.robot.actuated))
        if command.shape != expected:
            raise ValueError(f"command has shape {command.shape}, expected {expected}")
        return command

    def _check_substeps(self, n_substeps: int | np.ndarray | None) -> np.ndarray:
        """(N,) physics steps per environment for ``step``'s n_substeps."""
        if n_substeps is None:
            return np.full(self.num_envs, self.robot.decimation, dtype=np.int64)
        steps = np.broadcast_to(np.asarray(n_substeps), (self.num_envs,))
        if not np.all(steps == np.round(steps)) or steps.min() < 1:
            raise ValueError(f"n_substeps must be whole numbers >= 1, got {n_substeps}")
        return steps.astype(np.int64)

    def _common_substeps(self, n_substeps: int | np.ndarray | None) -> int:
        """The one substep count of a backend that steps every environment together (MuJoCo's
        batch, PyBullet's world); different counts per environment are refused by name."""
        steps = self._check_substeps(n_substeps)
        if np.any(steps != steps[0]):
            raise UnsupportedParamError(
                f"the {self.name} backend steps all environments together: it cannot apply per-environment "
                "control-period jitter (different n_substeps per environment)"
            )
        return int(steps[0])

    def _check_state(self, state: JointState, n: int) -> None:
        expected = (n, self.robot.n_joints)
        if state.joint_pos.shape != expected or state.joint_vel.shape != expected:
            raise ValueError(f"state has shapes {state.joint_pos.shape}/{state.joint_vel.shape}, expected {expected}")


def actuator_demand(
    robot: Robot,
    params: ParamBatch,
    command: np.ndarray,
    joint_pos: np.ndarray,
    joint_vel: np.ndarray,
) -> np.ndarray:
    """Actuated-joint torque (N, A) a command asks for before the limit: the command itself, or
    kp (target - q) - kd qd for PD robots."""
    if robot.actuator_kind != "pd":
        return command
    idx = robot.actuated_index
    return params.kp(robot) * (command - joint_pos[:, idx]) - params.kd(robot) * joint_vel[:, idx]


def actuator_torque(
    robot: Robot,
    params: ParamBatch,
    command: np.ndarray,
    joint_pos: np.ndarray,
    joint_vel: np.ndarray,
) -> np.ndarray:
    """Actuated-joint torque (N, A) for a command, at one physics step; the one definition that the
    backends without native actuators use (MuJoCo's actuators are configured to the same law)."""
    limit = params.torque_limit(robot)
    return np.clip(actuator_demand(robot, params, command, joint_pos, joint_vel), -limit, limit)


def wrap_to_pi(angle: np.ndarray) -> np.ndarray:
    return (angle + np.pi) % (2 * np.pi) - np.pi
