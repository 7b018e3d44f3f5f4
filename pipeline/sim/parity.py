"""Backend parity: prove the interface before any transfer gap is reported.

Three checks per backend pair, at nominal parameters and at a perturbed set:

(a) forward dynamics: joint accelerations at random states (within joint limits) and random joint
    torques. Error = max over samples of ||a_x - a_y||_inf / max(||a_y||_inf, 1 rad/s²), so it is
    relative for large accelerations and absolute (rad/s²) near zero.
(b) open-loop rollouts: the same command sequence for 1 s of simulated time from the same state.
    Error = max over the trajectory of |q_x - q_y| (rad or m).
(c) a joint-limit rollout (robots with a limited actuated joint): one joint starts near its limit
    and a constant command presses it in for the rest of 0.5 s (``make_limit_rollout``).
    Error = max over the trajectory of |q_x - q_y| of that joint.

Tolerances (why these numbers; measured values are in the README):
- MuJoCo vs Pinocchio accelerations <= 1e-6 relative: both are exact rigid-body algorithms on the
  same inertias and agree to ~1e-15 at nominal. With Coulomb friction, MuJoCo solves frictionloss
  as a soft constraint (impedance 0.9999), which leaves ~1e-7 where a joint sticks.
- pairs with PyBullet <= 1e-3 relative: PyBullet's acceleration is read from one step,
  (v' - v) / h, and its friction motor is an iterative LCP (measured: <= 3e-9).
- rollouts, MuJoCo vs Pinocchio: the same integration scheme at the same timestep (semi-implicit
  Euler, implicit damping), so without friction they differ by round-off, which a chaotic system
  (acrobot) amplifies: 1e-6 rad (or m) over 1 s. With Coulomb friction MuJoCo's soft constraint
  differs by its impedance where a joint sticks: 1e-4.
- rollouts with PyBullet: PyBullet integrates damping explicitly, which differs from the implicit
  scheme by O(h D / M) per step: measured 3e-5 to 3e-4 rad over 1 s on the shipped robots, 1.5e-3
  on a light third-party double pendulum (h D / M = 0.1): 1e-2. Where h D / M >= 1 PyBullet is
  sub-stepped (``pybullet_backend.damping_substeps``): the xArm7 (28.6 on its wrist) in 30, 4e-4. Interface bugs (joint order,
  inertia import, default motors) show as 1e-1 to 1 rad.
- limit rollouts: every engine enforces the limit, but not alike. MuJoCo's is a soft constraint
  (solref 0.02 s, see ``mjcf.py``) that yields on impact and under the press; PyBullet's is
  corrected towards the limit by ERP over a few steps; the Pinocchio backend's is rigid and
  inelastic (``pinocchio_backend.py``). The pushed joint differs by how far each lets it past the
  limit. Measured (``python -m pipeline parity``, impact at about 1 rad/s or m/s): MuJoCo 1.2e-2
  rad past the Panda's joint 4 on impact (4e-3 once pressed in), 6e-3 m on the cart-pole;
  PyBullet <= 4e-4; Pinocchio 0. So pairs with MuJoCo <= 1.2e-2, PyBullet vs Pinocchio <= 2.4e-3.
  Tolerances: 3e-2 with MuJoCo, 1e-2 otherwise (PyBullet yields up to 5e-3 under a saturated
  push). A backend without the limit shows as the joint's travel past it within 0.5 s: 0.13 rad
  on the Panda (its PD target is only 0.05 rad past), 0.31 m on the cart-pole.
- robots with mimic joints (``Robot.mimic_joints``, derived coordinates outside the canonical state):
  Pinocchio is exact (its own mimic joints: the reduced-coordinate model), MuJoCo's coupling is a soft
  joint equality (impedance 0.9999 at most, ``mjcf._stiffen_mimics``), PyBullet's a gear constraint in
  its iterative LCP. Pairs with MuJoCo: accelerations <= MIMIC_FD_TOLERANCE = 1e-3 (measured 1.6e-4 on
  the Panda's fingers: the 1e-4 of the coupling's acceleration that the impedance leaves), rollouts
  <= MIMIC_ROLLOUT_TOLERANCE = 1e-4 (measured 1.5e-6 on tests' mimic arm, 6e-8 on the Panda; MuJoCo's
  implicit damping acts on the followed joint's dof alone and pulls the pair apart by h D / M per step,
  which the equality then pulls back). A 'mimic' row per backend reports max |q_mimic - (m q_ref + c)|
  over the rollout and the limit rollout, read from the engine's own mimic joint: MIMIC_TOLERANCE,
  Pinocchio 1e-12 (0 by construction), MuJoCo 1e-5 (measured 3e-7 on the Panda, 1e-6 on the arm),
  PyBullet 1e-5 (3e-6: the LCP's early stop where the followed joint's friction sticks). Under fast
  passive motion (random 2 rad/s states falling for 0.4 s) MuJoCo lets the mimic lag up to 1.2e-4 m on the
  Panda's damped fingers (7e-7 with their damping off), PyBullet 4e-6.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations

import numpy as np

from pipeline.config import ConfigError
from pipeline.sim import BACKENDS, JointState, make_simulator, simulator_class
from pipeline.sim.reference import RigidBodyReference
from randomization import PARAM_FIELDS, ParamBatch, PhysicsParams
from robots import Robot, RobotError

EXACT_PAIR = frozenset({"mujoco", "pinocchio"})
"""The pair that shares one integration scheme and exact rigid-body algorithms."""
FD_TOLERANCE = {True: 1e-6, False: 1e-3}
"""By 'is the exact pair'."""
ROLLOUT_TOLERANCE = {
    (True, "nominal"): 1e-6,
    (True, "perturbed"): 1e-4,
    (False, "nominal"): 1e-2,
    (False, "perturbed"): 1e-2,
}
"""By ('is the exact pair', condition)."""
MIMIC_FD_TOLERANCE = 1e-3
"""Accelerations of pairs with MuJoCo on a robot with mimic joints (its coupling is soft; module docstring)."""
MIMIC_ROLLOUT_TOLERANCE = 1e-4
"""Rollouts of pairs with MuJoCo on a robot with mimic joints (its soft coupling lags; module docstring)."""
MIMIC_TOLERANCE = {"pinocchio": 1e-12, "mujoco": 1e-5, "pybullet": 1e-5}
"""'mimic' rows, by backend: max |q_mimic - (m q_ref + c)| over the rollouts, rad or m (module docstring)."""
LIMIT_TOLERANCE = {True: 3e-2, False: 1e-2}
"""Limit rollouts, by 'MuJoCo is in the pair' (its soft limit yields; see the module docstring)."""
LIMIT_DURATION_S = 0.5
"""Length of the limit rollout: the pushed joint arrives within its first half and is pressed in
for the rest, long enough for MuJoCo's soft limit (time constant 0.02 s) to settle."""
LIMIT_GAP = 0.1
"""The pushed joint starts this far inside its limit (rad or m; a quarter of the range if smaller)."""
LIMIT_REACHED = 1e-4
"""A pushed joint that stays further than this inside its limit (rad or m) never reached it."""
LIMIT_PRESS = 0.05
"""PD robots: the pushed joint's target lies this far past its limit (rad or m)."""
MIN_SLIDING_SPEED = 0.2
"""Sampled joint speeds are at least this (rad/s or m/s) so Coulomb friction slides, where its
force is unambiguous (-F sign v) in every engine; at rest it is set-valued."""


def perturbed_params(robot: Robot) -> PhysicsParams:
    """The perturbed set the parity check must also pass: masses x1.3, added damping, friction and
    armature, and the other mappings too (inertia, COM, PD gains, torque limits).

    Damping, friction and armature are sized by each joint's inertia at the default pose (a 20 g
    wrist and a 5 kg shoulder get the same relative perturbation): damping with a 10 s time
    constant, friction able to decelerate the joint at 2 rad/s², armature 10 % of the inertia.
    """
    inertia = np.diag(RigidBodyReference(robot).joint_inertia(np.array(robot.default_pose)))
    return PhysicsParams(
        link_mass_scale={n: 1.3 for n in robot.link_names},
        link_inertia_scale={n: 0.8 for n in robot.link_names},
        link_com_offset_m={n: (0.01, -0.005, 0.02) for n in robot.link_names},
        joint_damping_delta={n: 0.1 * m for n, m in zip(robot.joint_names, inertia, strict=True)},
        joint_friction_delta={n: 2.0 * m for n, m in zip(robot.joint_names, inertia, strict=True)},
        joint_armature_delta={n: 0.1 * m for n, m in zip(robot.joint_names, inertia, strict=True)},
        pd_gain_scale={n: 1.2 for n in robot.actuated},
        torque_limit_scale={n: 0.9 for n in robot.actuated},
    )


def restrict(params: PhysicsParams, supported: frozenset[str]) -> tuple[PhysicsParams, tuple[str, ...]]:
    """Params with the fields outside ``supported`` left nominal, and the names of those dropped."""
    data = params.to_dict()
    dropped = tuple(name for name in PARAM_FIELDS if data[name] and name not in supported)
    return PhysicsParams.from_dict({k: v for k, v in data.items() if k not in dropped}), dropped


def sample_states(robot: Robot, n: int, rng: np.random.Generator) -> tuple[JointState, np.ndarray]:
    """Random states within the joint limits, and joint torques g(q) + M(q) u, u ~ U(-20, 20) rad/s².

    Torques are sized by the robot's own inertia, not drawn up to the URDF effort limit: a limit of
    35 N·m on a 20 g link means 1e5 rad/s², where friction is set-valued in every sample.
    """
    lower, upper = robot.position_limits()
    lower = np.where(np.isfinite(lower), lower, -np.pi)
    upper = np.where(np.isfinite(upper), upper, np.pi)
    # Stay clear of the limits: every backend resolves them there, each its own way (the limit
    # rollout compares that).
    margin = 0.05 * (upper - lower)
    pos = rng.uniform(lower + margin, upper - margin, size=(n, robot.n_joints))
    speed = rng.uniform(MIN_SLIDING_SPEED, 2.0, size=(n, robot.n_joints))
    vel = speed * rng.choice([-1.0, 1.0], size=(n, robot.n_joints))
    u = rng.uniform(-20.0, 20.0, size=(n, robot.n_joints))
    ref = RigidBodyReference(robot)
    torque = np.array([ref.gravity_torque(pos[i]) + ref.joint_inertia(pos[i]) @ u[i] for i in range(n)])
    return JointState(pos, vel), torque


def sliding_mask(robot: Robot, params: PhysicsParams, state: JointState, torque: np.ndarray) -> np.ndarray:
    """(N,) True where every joint with Coulomb friction keeps its direction of motion for 3 steps.

    Friction is set-valued where a joint can stop within a step, and each engine regularises that
    differently (MuJoCo's soft constraint leaves ~1e-5 relative there), so the acceleration check
    compares friction where it is -F sign(v) in every engine; sticking is compared in rollouts.
    """
    resolved = ParamBatch.from_params(robot, params, 1)
    has_friction = resolved.joint_friction(robot)[0] > 0
    if not has_friction.any():
        return np.ones(state.num_envs, dtype=bool)
    frictionless = params.to_dict()
    frictionless["joint_friction_delta"] = {j.name: -j.friction for j in robot.joints}
    ref = RigidBodyReference(robot, PhysicsParams.from_dict(frictionless))
    acc = np.array(
        [ref.forward_dynamics(q, qd, tau) for q, qd, tau in zip(state.joint_pos, state.joint_vel, torque, strict=True)]
    )
    keeps = np.abs(state.joint_vel) > 3.0 * robot.timestep_s * np.abs(acc)
    return np.all(keeps | ~has_friction, axis=1)


@dataclass(frozen=True)
class Rollout:
    """An open-loop experiment: start state and one command per control step."""

    start: JointState
    commands: np.ndarray
    """(steps, A) torques or PD targets."""
    substeps: int
    """Physics steps each command is held for."""


def make_rollout(robot: Robot, params: PhysicsParams, duration_s: float, rng: np.random.Generator) -> Rollout:
    """Open-loop commands that keep any robot inside its joint limits for the whole rollout.

    Torque robots: the torques that track a smooth reference motion, from Pinocchio's inverse
    dynamics at the given parameters. Each joint moves monotonically, q(t) = q0 + A sin(pi t / 3T),
    by at most 0.5 rad (or m) and half the way to its limit, so velocities never cross zero
    (no stick-slip) and no limit is touched (each engine resolves limits its own way: the limit
    rollout compares that). Random torques at a URDF's effort limit would fling light links into their
    limits. Unactuated joints get no torque and move passively.
    PD robots: position targets within 0.3 rad of the default pose, held per control step.
    """
    idx = robot.actuated_index
    q0 = np.array(robot.default_pose)
    if robot.actuator_kind == "pd":
        steps = max(1, round(duration_s / robot.control_dt_s))
        targets = q0[idx] + rng.uniform(-0.3, 0.3, size=(steps, len(idx)))
        return Rollout(JointState(q0[None], np.zeros((1, robot.n_joints))), targets, robot.decimation)
    # One torque per physics step: a torque held for a whole control period would let a light,
    # gravity-unstable arm drift off the reference into its limits.
    steps = max(1, round(duration_s / robot.timestep_s))
    lower, upper = robot.position_limits()
    direction = rng.choice([-1.0, 1.0], size=robot.n_joints)
    room = np.where(direction > 0, upper - q0, q0 - lower)
    amplitude = direction * np.minimum(0.5, 0.5 * room) * rng.uniform(0.5, 1.0, size=robot.n_joints)
    total_s = steps * robot.timestep_s
    w = np.pi / (3 * total_s)
    ref = RigidBodyReference(robot, params)
    commands = []
    for k in range(steps):
        t = k * robot.timestep_s
        pos = q0 + amplitude * np.sin(w * t)
        vel = amplitude * w * np.cos(w * t)
        acc = -amplitude * w**2 * np.sin(w * t)
        commands.append(ref.inverse_dynamics(pos, vel, acc)[idx])
    limit = np.array(robot.torque_limit)
    start = JointState(q0[None], (amplitude * w)[None])
    return Rollout(start, np.clip(np.array(commands), -limit, limit), 1)


@dataclass(frozen=True)
class LimitRollout:
    """A rollout that presses one joint into one of its position limits."""

    rollout: Rollout
    joint: int
    """Canonical index of the pushed joint."""
    limit: float
    """The limit it is pressed into (rad or m)."""
    side: float
    """-1 for its lower limit, +1 for its upper."""


def make_limit_rollout(robot: Robot, params: PhysicsParams) -> LimitRollout | None:
    """One actuated joint pressed into a position limit by a constant command for LIMIT_DURATION_S
    (None if the robot has no limited actuated joint).

    The joint is the actuated one whose default pose is nearest a finite limit (the Panda's joint 4,
    the one reach policies drove past its limit; the cart-pole's slider), pushed toward that
    limit; the others start at the default pose. It starts at rest LIMIT_GAP inside the limit.
    Torque robots: constant joint torques g(q0) (holding the start pose against gravity), plus on
    the pushed joint M_jj * alpha toward the limit, alpha = 8 gap / T^2: alone it would arrive
    halfway through the run at 4 gap / T (0.8 rad/s or m/s), then stay pressed in; clipped to the
    torque limit.
    PD robots: targets at the start pose, the pushed joint's LIMIT_PRESS past its limit (a press
    of kp * LIMIT_PRESS, the gentle end of what a target past a limit does; the Panda's joint 4
    arrives after 0.08 s at about 1 rad/s).
    """
    lower, upper = robot.position_limits()
    q0 = np.array(robot.default_pose)
    idx = robot.actuated_index
    candidates = []
    for k in idx:
        for side, limit in ((-1.0, lower[k]), (1.0, upper[k])):
            if np.isfinite(limit):
                candidates.append((abs(q0[k] - limit), int(k), side, float(limit)))
    if not candidates:
        return None
    _, joint, side, limit = min(candidates)
    gap = min(LIMIT_GAP, 0.25 * (upper[joint] - lower[joint]))
    start = q0.copy()
    start[joint] = limit - side * gap
    state = JointState(start[None], np.zeros((1, robot.n_joints)))
    steps = max(1, round(LIMIT_DURATION_S / robot.control_dt_s))
    if robot.actuator_kind == "pd":
        target = start[idx].copy()
        target[list(idx).index(joint)] = limit + side * LIMIT_PRESS
        return LimitRollout(Rollout(state, np.tile(target, (steps, 1)), robot.decimation), joint, limit, side)
    ref = RigidBodyReference(robot, params)
    alpha = 8.0 * gap / (steps * robot.control_dt_s) ** 2
    torque = ref.gravity_torque(start)
    torque[joint] += side * ref.joint_inertia(start)[joint, joint] * alpha
    limit_nm = np.array(robot.torque_limit)
    command = np.clip(torque[idx], -limit_nm, limit_nm)
    return LimitRollout(Rollout(state, np.tile(command, (steps, 1)), robot.decimation), joint, limit, side)


@dataclass(frozen=True)
class ParityRow:
    condition: str
    """'nominal' or 'perturbed'."""
    check: str
    """'accel' (forward dynamics, relative), 'rollout' (max |q| difference over 1 s) or 'limit'
    (the same, one joint pressed into its limit)."""
    pair: tuple[str, ...]
    """The two backends compared; one backend for a 'mimic' row."""
    error: float
    tolerance: float
    dropped: tuple[str, ...] = ()
    """Parameters left nominal for this pair because a backend cannot express them."""
    note: str = ""

    @property
    def passed(self) -> bool:
        return bool(np.isfinite(self.error) and self.error <= self.tolerance)


def _accel_row(robot, condition, pair, params, dropped, state, torque) -> ParityRow:
    a, b = pair
    samples = state.num_envs
    sliding = sliding_mask(robot, params, state, torque)
    note = ""
    if sliding.sum() < max(1, samples // 4):  # none sliding: a few samples can all stick
        # Friction this strong sticks nearly everywhere: compare the rigid-body and damping
        # terms without it here (the rollouts still compare friction, sticking included).
        data = params.to_dict()
        data["joint_friction_delta"] = {j.name: -j.friction for j in robot.joints}
        params = PhysicsParams.from_dict(data)
        note = f"friction left out: it sticks in {samples - int(sliding.sum())} of {samples} states"
        sliding = np.ones(samples, dtype=bool)
    elif not sliding.all():
        note = f"{int(sliding.sum())} of {samples} states slide; friction is set-valued in the others"
    acc = {}
    for name in pair:
        sim = make_simulator(name, robot, samples)
        sim.set_params(ParamBatch.from_params(robot, params, samples))
        acc[name] = sim.forward_dynamics(state, torque)
        sim.close()
    scale = np.maximum(np.abs(acc[b]).max(axis=1), 1.0)
    errors = np.abs(acc[a] - acc[b]).max(axis=1) / scale
    tol = FD_TOLERANCE[frozenset(pair) == EXACT_PAIR]
    if robot.mimic_joints and "mujoco" in pair:
        tol = max(tol, MIMIC_FD_TOLERANCE)
    return ParityRow(condition, "accel", pair, float(np.max(errors[sliding])), tol, dropped, note)


def _trajectories(robot, pair, params, rollout: Rollout) -> dict[str, np.ndarray]:
    """Per backend of the pair: joint positions (steps, J) after each command of the rollout."""
    trajectories = {}
    for name in pair:
        sim = make_simulator(name, robot, 1)
        sim.set_params(ParamBatch.from_params(robot, params, 1))
        sim.reset(rollout.start)
        traj = []
        for command in rollout.commands:
            sim.step(command[None], rollout.substeps)
            traj.append(sim.state().joint_pos[0])
        trajectories[name] = np.array(traj)
        sim.close()
    return trajectories


def _rollout_row(robot, condition, pair, params, dropped, rollout: Rollout) -> ParityRow:
    trajectories = _trajectories(robot, pair, params, rollout)
    a, b = pair
    error = float(np.max(np.abs(trajectories[a] - trajectories[b])))
    at_limit = [name for name, traj in trajectories.items() if _touches_limit(robot, traj)]
    notes = [f"joint limit reached in {', '.join(at_limit)}: limits are resolved differently"] if at_limit else []
    if "pybullet" in pair:
        notes += explicit_damping_warnings(robot, params)
    note = "; ".join(notes)
    tol = ROLLOUT_TOLERANCE[(frozenset(pair) == EXACT_PAIR, condition)]
    if robot.mimic_joints and "mujoco" in pair:
        tol = max(tol, MIMIC_ROLLOUT_TOLERANCE)
    return ParityRow(condition, "rollout", pair, error, tol, dropped, note)


def _limit_row(robot, condition, pair, params, dropped, press: LimitRollout) -> ParityRow:
    trajectories = _trajectories(robot, pair, params, press.rollout)
    a, b = pair
    # The pushed joint only: the jolt of a stop reaches the other joints too, but an arm held by
    # constant torques is gravity-unstable, and a 1e-3 difference in that jolt grows without bound
    # (a third-party SO-101's wrist: 0.37 rad within 1 s). The ordinary rollouts cover the rest.
    error = float(np.max(np.abs(trajectories[a][:, press.joint] - trajectories[b][:, press.joint])))
    side = "lower" if press.side < 0 else "upper"
    depth = {
        name: float(np.max(press.side * (traj[:, press.joint] - press.limit))) for name, traj in trajectories.items()
    }
    note = f"{robot.joint_names[press.joint]} pressed into its {side} limit; deepest past it: " + ", ".join(
        f"{name} {d if d > 0 else 0.0:.1e}" for name, d in depth.items()
    )
    short = [name for name, d in depth.items() if d < -LIMIT_REACHED]
    if short:
        # Coupling can hold a weak joint off its limit (a light gripper on a falling arm).
        note += f"; it never reached the limit in {', '.join(short)}: that much of this row compares no limit"
    tol = LIMIT_TOLERANCE["mujoco" in pair]
    return ParityRow(condition, "limit", pair, error, tol, dropped, note)


def run_parity(
    robot: Robot,
    samples: int = 64,
    seed: int = 0,
    duration_s: float = 1.0,
    backends: tuple[str, ...] = BACKENDS,
) -> list[ParityRow]:
    if robot.floating_base:
        raise RobotError(
            f"robot '{robot.name}' has a floating base: its interface check is "
            f"`python -m pipeline conformance --robot {robot.name}` (free fall, contacts, limits)"
        )
    if samples < 1:
        raise ConfigError(f"parity needs at least 1 sample (--samples), got {samples}")
    rows: list[ParityRow] = []
    conditions = {"nominal": PhysicsParams(), "perturbed": perturbed_params(robot)}
    for c, (condition, params) in enumerate(conditions.items()):
        state, torque = sample_states(robot, samples, np.random.default_rng([seed, c]))
        for pair in combinations(backends, 2):
            pair_params, dropped = restrict(
                params, simulator_class(pair[0]).supported_params & simulator_class(pair[1]).supported_params
            )
            rows.append(_accel_row(robot, condition, pair, pair_params, dropped, state, torque))
            # The same draw for every pair; the reference torques use the pair's own parameters.
            rollout = make_rollout(robot, pair_params, duration_s, np.random.default_rng([seed, c, 2]))
            rows.append(_rollout_row(robot, condition, pair, pair_params, dropped, rollout))
            press = make_limit_rollout(robot, pair_params)
            if press is not None:
                rows.append(_limit_row(robot, condition, pair, pair_params, dropped, press))
        for name in backends if robot.mimic_joints else ():
            own, dropped = restrict(params, simulator_class(name).supported_params)
            rollout = make_rollout(robot, own, duration_s, np.random.default_rng([seed, c, 2]))
            rows.append(_mimic_row(robot, condition, name, own, dropped, rollout, make_limit_rollout(robot, own)))
    return rows


def _mimic_row(robot, condition, name, params, dropped, rollout: Rollout, press: LimitRollout | None) -> ParityRow:
    """How well one backend holds the mimic relations: max |q_mimic - (m q_ref + c)| (rad or m) over the
    rollout and the limit rollout, read from the engine's own mimic joints (``mimic_state``)."""
    errors = np.zeros(len(robot.mimic_joints))
    for experiment in (rollout, None if press is None else press.rollout):
        if experiment is None:
            continue
        sim = make_simulator(name, robot, 1)
        sim.set_params(ParamBatch.from_params(robot, params, 1))
        sim.reset(experiment.start)
        for command in experiment.commands:
            sim.step(command[None], experiment.substeps)
            held = np.abs(sim.mimic_state()[0] - robot.mimic_positions(sim.state().joint_pos))[0]
            errors = np.maximum(errors, held)
        sim.close()
    worst = robot.mimic_joints[int(np.argmax(errors))]
    note = f"worst: {worst.name} = {worst.mimic.multiplier:g} {worst.mimic.joint} + {worst.mimic.offset:g}"
    return ParityRow(condition, "mimic", (name,), float(errors.max()), MIMIC_TOLERANCE.get(name, 0.0), dropped, note)


def parity_json(robot: Robot, rows: list[ParityRow]) -> dict:
    """The table as JSON (``runs/parity/<robot>.json`` and ``parity.json`` in an evaluate output)."""
    return {
        "robot": robot.name,
        "passed": all(r.passed for r in rows),
        "rows": [
            {
                "condition": r.condition,
                "check": r.check,
                "pair": list(r.pair),
                "error": r.error,
                "tolerance": r.tolerance,
                "passed": r.passed,
                "dropped": list(r.dropped),
                "note": r.note,
            }
            for r in rows
        ],
    }


def explicit_damping_warnings(robot: Robot, params: PhysicsParams) -> list[str]:
    """How PyBullet sub-steps the robot (``pybullet_backend.damping_substeps``), and the joints whose
    damping its explicit integration still cannot take at that step h / k.

    Explicit damping is stable while (h / k) D / M_jj < 2 (M_jj the joint's inertia at the default
    pose, at these parameters); the sub-steps are chosen for < 1 at nominal."""
    from pipeline.sim.pybullet_backend import damping_substeps, substep_note

    k = damping_substeps(robot)[0]
    ref = RigidBodyReference(robot, params)
    inertia = np.diag(ref.joint_inertia(np.array(robot.default_pose)))
    ratio = robot.timestep_s / k * ref.joint_damping / inertia
    note = substep_note(robot)
    return ([note] if note else []) + [
        f"PyBullet's explicit damping is unstable on {name} (h D / M = {r:.3g} at its step, needs < 2)"
        for name, r in zip(robot.joint_names, ratio, strict=True)
        if r >= 2.0
    ]


def _touches_limit(robot: Robot, trajectory: np.ndarray) -> bool:
    lower, upper = robot.position_limits()
    margin = 1e-3 * np.where(np.isfinite(upper - lower), upper - lower, 1.0)
    return bool(np.any(trajectory <= lower + margin) or np.any(trajectory >= upper - margin))


def format_table(robot: Robot, rows: list[ParityRow]) -> str:
    header = (
        f"parity for {robot.name}: {robot.n_joints} joints, {robot.actuator_kind} actuators, dt {robot.timestep_s:g} s"
    )
    lines = [header, f"{'condition':<10} {'check':<8} {'pair':<20} {'max error':>10} {'tolerance':>10}  result"]
    for r in rows:
        notes = ([f"{', '.join(r.dropped)} left nominal"] if r.dropped else []) + ([r.note] if r.note else [])
        note = f"  ({'; '.join(notes)})" if notes else ""
        verdict = "ok" if r.passed else "FAIL"
        lines.append(
            f"{r.condition:<10} {r.check:<8} {' vs '.join(r.pair):<20} {r.error:>10.2e} {r.tolerance:>10.0e}  {verdict}{note}"
        )
    return "\n".join(lines)
