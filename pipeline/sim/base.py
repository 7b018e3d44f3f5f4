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

Floating-base robots (``robot.floating_base``, the legged ones) carry a ``BaseState`` in their
``JointState`` (conventions stated there) and touch the ground -- a plane, or the tiles of
``set_uneven_ground`` -- with their feet only (the sphere collisions of ``robot.feet``): one Coulomb coefficient per foot (``foot_friction_scale`` x
``robot.ground_friction``), no rolling or torsional friction, no restitution. Each engine keeps its own
contact model -- MuJoCo's soft contacts, Bullet's LCP with ERP, the proxy's rigid NCP -- which is the
sim-to-sim contact gap the conformance suite (``pipeline.sim.conformance``) measures. A tilted ground
(``set_ground_slope``) is realised as gravity tilted the other way: a rigid world and its gravity turned
together are the same physics, and the states stay in the plane's frame (x downhill, z its normal).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from pipeline.sim.terrain import TileGround
from randomization import PARAM_FIELDS, ParamBatch, ParamError
from robots import Robot


@dataclass(frozen=True)
class BaseState:
    """Pose and twist of N floating bases: the frame of ``robot.base_link`` (the trunk).

    Every backend converts to these conventions at its boundary: MuJoCo's free joint already stores
    them (qpos wxyz, qvel world-linear then body-angular); Pinocchio's free flyer stores xyzw and a
    body-frame linear velocity; PyBullet reports its base link's *inertial* frame (the COM), xyzw,
    with a world-frame angular velocity.
    """

    pos_w: np.ndarray
    """(N, 3) m: the base frame's origin, world frame."""
    quat_wxyz: np.ndarray
    """(N, 4): the base orientation, unit quaternion, scalar first (body-to-world)."""
    lin_vel_w: np.ndarray
    """(N, 3) m/s: the velocity of the base frame's origin, world axes."""
    ang_vel_b: np.ndarray
    """(N, 3) rad/s: the angular velocity, base axes (what an IMU's gyroscope reads)."""

    def take(self, ids: np.ndarray) -> BaseState:
        return BaseState(self.pos_w[ids], self.quat_wxyz[ids], self.lin_vel_w[ids], self.ang_vel_b[ids])

    @staticmethod
    def at_rest(pos_w: np.ndarray) -> BaseState:
        """Upright bases at rest at ``pos_w`` (N, 3)."""
        n = pos_w.shape[0]
        quat = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
        return BaseState(np.array(pos_w, dtype=float), quat, np.zeros((n, 3)), np.zeros((n, 3)))


@dataclass(frozen=True)
class JointState:
    """Canonical state of N robots, joint columns in ``robot.joint_names`` order; ``base`` holds
    the floating base of legged robots (None for fixed-base ones)."""

    joint_pos: np.ndarray
    """(N, J) rad or m. Continuous joints are unwrapped angles."""
    joint_vel: np.ndarray
    """(N, J) rad/s or m/s."""
    base: BaseState | None = None

    @property
    def num_envs(self) -> int:
        return self.joint_pos.shape[0]

    def take(self, ids: np.ndarray) -> JointState:
        base = self.base.take(ids) if self.base is not None else None
        return JointState(self.joint_pos[ids], self.joint_vel[ids], base)


@dataclass(frozen=True)
class FootContacts:
    """Ground contact of N robots' feet, columns in ``robot.feet`` order (no columns without feet)."""

    normal_force_n: np.ndarray
    """(N, F) N: the ground's force on each foot along the plane normal, at the last physics step."""
    in_contact: np.ndarray
    """(N, F) bool: the foot pushed on the ground at the last physics step (normal force > 0)."""


BASE_DOFS = 6
"""Columns ahead of the joints in a floating-base ``forward_dynamics`` result."""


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
        forces (damping, friction) of the current parameters; actuators are bypassed, and so are
        contacts. A floating-base robot gets (N, 6 + J): first the time derivatives of the base's
        ``lin_vel_w`` (world axes) and ``ang_vel_b`` (base axes), then the joints."""

    def foot_contacts(self) -> FootContacts:
        """Per-foot normal force and contact state at the last physics step. Robots without feet
        get zero columns; a legged backend overrides this."""
        if self.robot.feet:
            raise NotImplementedError(f"the {self.name} backend does not report foot contacts")
        empty = np.zeros((self.num_envs, 0))
        return FootContacts(empty, empty.astype(bool))

    def untrusted(self) -> np.ndarray:
        """(N,) True where the physics since the environment's last reset cannot be trusted although
        the state is finite (a contact solve that did not converge); the task environment ends such an
        episode as diverged. Backends without such a failure mode report none."""
        return np.zeros(self.num_envs, dtype=bool)

    def set_uneven_ground(self, ground: TileGround | None) -> None:
        """Replace the flat ground of every environment by ``ground``'s tiles (a fixed terrain per
        environment index, ``pipeline.sim.terrain``), or restore the plane with None. Call it before
        ``reset``: a backend may rebuild its world."""
        raise UnsupportedParamError(f"the {self.name} backend cannot model uneven ground")

    def set_ground_slope(self, slope_rad: np.ndarray) -> None:
        """Tilt the ground of each environment (N,) rad about the world y axis, downhill towards +x;
        realised as gravity g (sin a, 0, -cos a) in the plane's frame (see the module docstring).
        Takes effect at the next ``step``."""
        raise UnsupportedParamError(f"the {self.name} backend cannot tilt the ground")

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
        if self.robot.floating_base != (state.base is not None):
            which = "needs" if self.robot.floating_base else "has no"
            raise ValueError(f"robot '{self.robot.name}' {which} a floating base, and the state disagrees")
        if state.base is not None:
            b = state.base
            shapes = (b.pos_w.shape, b.quat_wxyz.shape, b.lin_vel_w.shape, b.ang_vel_b.shape)
            if shapes != ((n, 3), (n, 4), (n, 3), (n, 3)):
                raise ValueError(
                    f"base state has shapes {shapes}, expected (N, 3), (N, 4), (N, 3), (N, 3) with N = {n}"
                )


def gravity_in_plane(slope_rad: np.ndarray, g: float = 9.81) -> np.ndarray:
    """(N, 3) gravity in the frame of a ground tilted by ``slope_rad`` about y (downhill +x)."""
    slope = np.asarray(slope_rad, dtype=float).reshape(-1)
    return g * np.stack([np.sin(slope), np.zeros_like(slope), -np.cos(slope)], axis=1)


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
