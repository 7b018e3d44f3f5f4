"""Mimic and locked joints in every engine: parity's rows pass on them, the mimic relation holds in each
backend to its stated tolerance, a locked joint's robot moves as the full robot held at that position,
and the accelerations of the free joints are the reduced-coordinate dynamics."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pybullet as pb
import pytest

from pipeline.sim import make_simulator, pybullet_backend
from pipeline.sim.parity import (
    FD_TOLERANCE,
    MIMIC_FD_TOLERANCE,
    MIMIC_TOLERANCE,
    format_table,
    run_parity,
    sample_states,
)
from randomization import ParamBatch, PhysicsParams
from robots import Robot, robot_from_urdf
from robots.model import build_robot
from robots.urdf import parse_urdf
from tests.robots.test_mimic import mimic_urdf
from tests.support import ERD

PANDA = ERD / "panda_description" / "urdf" / "panda.urdf"
BACKENDS = ("mujoco", "pybullet", "pinocchio")
FD_BOUND = {"mujoco": MIMIC_FD_TOLERANCE, "pybullet": FD_TOLERANCE[False], "pinocchio": 1e-12}
"""Relative acceleration error against the independent reduced-coordinate dynamics, per backend."""


def _failures(rows):
    return [f"{r.condition} {r.check} {r.pair}: {r.error:.3g} > {r.tolerance:g} {r.note}" for r in rows if not r.passed]


def _mimic_robot() -> Robot:
    return build_robot(parse_urdf(mimic_urdf()), {}, "inline")


def _frictionless(robot: Robot) -> PhysicsParams:
    """Nominal parameters without Coulomb friction (set-valued; parity's accel rows mask it instead)."""
    return PhysicsParams(joint_friction_delta={j.name: -j.friction for j in robot.joints})


def _relative_error(a: np.ndarray, reference: np.ndarray) -> float:
    return float(np.max(np.abs(a - reference).max(axis=1) / np.maximum(np.abs(reference).max(axis=1), 1.0)))


def test_parity_passes_with_a_mimic_joint_and_shows_each_engine_holds_it():
    robot = _mimic_robot()
    rows = run_parity(robot, samples=16)
    assert not _failures(rows), format_table(robot, rows)
    mimic = {(r.condition, r.pair[0]): r for r in rows if r.check == "mimic"}
    assert set(mimic) == {(c, b) for c in ("nominal", "perturbed") for b in BACKENDS}
    for (_, backend), row in mimic.items():
        assert row.error <= MIMIC_TOLERANCE[backend], row
    assert mimic["nominal", "pinocchio"].error == 0.0  # no coordinate of its own: the relation itself


def _reduced_accelerations(robot: Robot, state, torque) -> np.ndarray:
    """Free-joint accelerations from the *unconstrained* Pinocchio model of the physics URDF (the mimic
    read as an independent joint), projected on q_full = G q + c: (G^T M G) a = G^T (tau - b) - D v,
    D the folded damping. Independent of every backend's mimic code."""
    model = pin.buildModelFromXML(robot.urdf.physics_urdf)  # mimic=False: one more dof
    data = model.createData()
    canonical = [model.idx_vs[model.getJointId(n)] for n in robot.joint_names]
    assert model.nv == robot.n_joints + len(robot.mimic_joints)
    out = []
    for q, v, tau in zip(state.joint_pos, state.joint_vel, torque, strict=True):
        g = np.zeros((model.nv, robot.n_joints))
        g[canonical, np.arange(robot.n_joints)] = 1.0
        q_full = np.zeros(model.nq)
        q_full[canonical] = q
        for joint, mq in zip(robot.mimic_joints, robot.mimic_positions(q[None])[0], strict=True):
            k = model.idx_vs[model.getJointId(joint.name)]
            g[k, robot.joint_names.index(joint.mimic.joint)] = joint.mimic.multiplier
            q_full[k] = mq
        mass = pin.crba(model, data, q_full)
        mass = np.triu(mass) + np.triu(mass, 1).T
        bias = pin.rnea(model, data, q_full, g @ v, np.zeros(model.nv))
        damping = np.array([j.damping for j in robot.joints])
        out.append(np.linalg.solve(g.T @ mass @ g, tau - g.T @ bias - damping * v))
    return np.array(out)


@pytest.mark.parametrize("backend", BACKENDS)
def test_mimic_accelerations_are_the_reduced_coordinate_dynamics(backend):
    robot = _mimic_robot()
    state, torque = sample_states(robot, 16, np.random.default_rng(3))
    reference = _reduced_accelerations(robot, state, torque)
    sim = make_simulator(backend, robot, 16)
    sim.set_params(ParamBatch.from_params(robot, _frictionless(robot), 16))
    error = _relative_error(sim.forward_dynamics(state, torque), reference)
    sim.close()
    assert error <= FD_BOUND[backend]


@pytest.mark.parametrize("backend", BACKENDS)
def test_the_mimic_relation_holds_under_fast_passive_motion(backend):
    """Random fast states, no command: the arm falls and swings for 0.4 s. MuJoCo's soft equality (and
    its implicit damping, which acts on the coordinate's dof alone) lets the mimic lag most."""
    robot = _mimic_robot()
    state, _ = sample_states(robot, 8, np.random.default_rng(4))
    sim = make_simulator(backend, robot, 8)
    sim.reset(state)
    worst = 0.0
    for _ in range(200):
        sim.step(np.zeros((8, len(robot.actuated))), 1)
        worst = max(worst, float(np.abs(sim.mimic_state()[0] - robot.mimic_positions(sim.state().joint_pos)).max()))
    sim.close()
    assert worst <= {"mujoco": 1e-3, "pybullet": 1e-4, "pinocchio": 0.0}[backend]


def test_the_mimic_row_fails_when_an_engine_drops_the_coupling(monkeypatch):
    monkeypatch.setattr(pybullet_backend.PybulletSimulator, "_couple_mimics", lambda self, body: None)
    rows = run_parity(_mimic_robot(), samples=4, backends=("pybullet", "pinocchio"))
    failed = {(r.check, r.pair) for r in rows if not r.passed}
    assert ("mimic", ("pybullet",)) in failed


# --- locked joints

LOCK = {"elbow": 0.4}
"""Locks the elbow, and with it the finger that mimics it."""


def _held_accelerations(free: Robot, locked: Robot, state, torque) -> np.ndarray:
    """The locked robot's accelerations as the full robot's with the locked joints held at their
    positions (at rest, no acceleration): a_f = M_ff^-1 (tau_f - b_f - D_f v_f), from the unlocked
    Pinocchio model (mimic included as Pinocchio's own mimic joint)."""
    from pipeline.sim.reference import PinocchioModel

    layout = PinocchioModel(free)
    data = layout.model.createData()
    index = [free.joint_names.index(n) for n in locked.joint_names]
    damping = np.array([j.damping for j in free.joints])[index]
    out = []
    for q, v, tau in zip(state.joint_pos, state.joint_vel, torque, strict=True):
        q_full, v_full = np.zeros(free.n_joints), np.zeros(free.n_joints)
        q_full[index], v_full[index] = q, v
        for name, value in LOCK.items():
            q_full[free.joint_names.index(name)] = value
        mass = layout.joint_inertia(layout.model, data, q_full)[np.ix_(index, index)]
        bias = layout.rnea(layout.model, data, q_full, v_full, np.zeros(free.n_joints))[index]
        out.append(np.linalg.solve(mass, tau - bias - damping * v))
    return np.array(out)


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_locked_joint_holds_under_gravity_and_load(backend):
    free = _mimic_robot()
    locked = build_robot(parse_urdf(mimic_urdf()), {"locked_joints": LOCK}, "robot.toml")
    assert locked.joint_names == ("shoulder", "wrist", "side")
    state, torque = sample_states(locked, 16, np.random.default_rng(5))  # torques: g(q) + M u, u up to 20 rad/s^2
    reference = _held_accelerations(free, locked, state, torque)
    sim = make_simulator(backend, locked, 16)
    sim.set_params(ParamBatch.from_params(locked, _frictionless(locked), 16))
    error = _relative_error(sim.forward_dynamics(state, torque), reference)
    # The engine has no degree of freedom left on the locked joints: nothing there can move.
    if backend == "mujoco":
        names = {sim.model.joint(i).name for i in range(sim.model.njnt)}
    elif backend == "pybullet":
        info = [sim.client.getJointInfo(sim.bodies[0], j) for j in range(sim.client.getNumJoints(sim.bodies[0]))]
        names = {i[1].decode() for i in info if i[2] != pb.JOINT_FIXED}
    else:
        names = set(sim.model.names)
    sim.close()
    assert not names & {"elbow", "finger_joint"}
    assert error <= {"mujoco": 1e-9, "pybullet": FD_TOLERANCE[False], "pinocchio": 1e-12}[backend]


def test_parity_passes_with_a_locked_joint():
    robot = build_robot(parse_urdf(mimic_urdf()), {"locked_joints": {"side": 0.2}}, "robot.toml")
    rows = run_parity(robot, samples=16)
    assert not _failures(rows), format_table(robot, rows)
    assert len([r for r in rows if r.check == "mimic"]) == 6


# --- the Panda with its gripper (example-robot-data): two fingers, one mimicking the other


def test_parity_passes_for_the_panda_with_its_gripper():
    robot = robot_from_urdf(PANDA)  # today: RobotError "joint 'panda_finger_joint2' uses <mimic>"
    assert robot.joint_names[-1] == "panda_finger_joint1"
    assert [j.name for j in robot.mimic_joints] == ["panda_finger_joint2"]
    rows = run_parity(robot)
    assert not _failures(rows), format_table(robot, rows)
    mimic = [r for r in rows if r.check == "mimic"]
    assert {r.pair for r in mimic} == {(b,) for b in BACKENDS} and len(mimic) == 6


def test_parity_passes_for_the_panda_with_its_fingers_locked():
    robot = robot_from_urdf(PANDA, {"locked_joints": {"panda_finger_joint1": 0.02}})
    assert robot.n_joints == 7 and not robot.mimic_joints
    rows = run_parity(robot, samples=16)
    assert not _failures(rows), format_table(robot, rows)
