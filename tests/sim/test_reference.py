"""The parity reference (rigid-body dynamics at given parameters) agrees with the Pinocchio
simulator, which builds its models with the same code, and the simulator's subclass hooks."""

from __future__ import annotations

import numpy as np
import pytest

import robots
from pipeline.sim import JointState, make_simulator
from pipeline.sim.parity import perturbed_params
from pipeline.sim.pinocchio_backend import PinocchioSimulator
from pipeline.sim.reference import RigidBodyReference
from randomization import ParamBatch, PhysicsParams
from randomization.profiles import PROFILES
from tests.support import FIXED_BASE_ROBOTS

CONDITIONS = ("nominal", "perturbed")


def _params(robot: robots.Robot, condition: str) -> PhysicsParams:
    return PhysicsParams() if condition == "nominal" else perturbed_params(robot)


def _sliding_motion(robot: robots.Robot, n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positions inside the limits, speeds >= 0.5 (friction slides over a step) and moderate
    accelerations: (n, J) each."""
    rng = np.random.default_rng(seed)
    lower, upper = robot.position_limits()
    lower = np.where(np.isfinite(lower), lower, -np.pi)
    upper = np.where(np.isfinite(upper), upper, np.pi)
    margin = 0.05 * (upper - lower)
    pos = rng.uniform(lower + margin, upper - margin, size=(n, robot.n_joints))
    vel = rng.uniform(0.5, 2.0, size=(n, robot.n_joints)) * rng.choice([-1.0, 1.0], size=(n, robot.n_joints))
    acc = rng.uniform(-5.0, 5.0, size=(n, robot.n_joints))
    return pos, vel, acc


def _relative_error(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b).max(axis=1) / np.maximum(np.abs(b).max(axis=1), 1.0)))


def _check_round_trip(robot: robots.Robot, params: PhysicsParams) -> None:
    n = 16
    pos, vel, acc = _sliding_motion(robot, n, seed=7)
    ref = RigidBodyReference(robot, params)
    torque = np.array([ref.inverse_dynamics(pos[i], vel[i], acc[i]) for i in range(n)])
    sim = make_simulator("pinocchio", robot, n)
    sim.set_params(ParamBatch.from_params(robot, params, n))
    # The simulator resolves friction on the next step's velocity; sliding, that is -F sign(v).
    assert _relative_error(sim.forward_dynamics(JointState(pos, vel), torque), acc) <= 1e-9
    back = np.array([ref.forward_dynamics(pos[i], vel[i], torque[i]) for i in range(n)])
    assert _relative_error(back, acc) <= 1e-9


@pytest.mark.parametrize("condition", CONDITIONS)
@pytest.mark.parametrize("name", FIXED_BASE_ROBOTS)  # the joint-space reference is fixed-base
def test_reference_inverse_dynamics_round_trips_through_the_simulator(name, condition):
    robot = robots.load(name)
    _check_round_trip(robot, _params(robot, condition))


@pytest.mark.parametrize("condition", CONDITIONS)
def test_reference_round_trips_on_a_branched_robot_with_a_continuous_joint(tree_robot, condition):
    assert any(j.type == "continuous" for j in tree_robot.joints)
    _check_round_trip(tree_robot, _params(tree_robot, condition))


@pytest.mark.parametrize("condition", CONDITIONS)
@pytest.mark.parametrize("name", FIXED_BASE_ROBOTS)  # the joint-space reference is fixed-base
def test_reference_and_simulator_build_the_same_model(name, condition):
    """One model builder: the reference's torques and inertia are the simulator's, bit for bit."""
    robot = robots.load(name)
    params = _params(robot, condition)
    pos, vel, acc = _sliding_motion(robot, 4, seed=3)
    ref = RigidBodyReference(robot, params)
    sim = make_simulator("pinocchio", robot, 2)
    sim.set_params(ParamBatch.from_params(robot, [PhysicsParams(), params]))
    for i in range(4):
        assert np.array_equal(
            ref.inverse_dynamics(pos[i], vel[i], acc[i]), sim.inverse_dynamics(pos[i], vel[i], acc[i], env=1)
        )
        assert np.array_equal(ref.joint_inertia(pos[i]), sim.joint_inertia(pos[i], env=1))
    np.testing.assert_array_equal(ref.joint_damping, sim.params.joint_damping(robot)[1])


@pytest.mark.parametrize("name", FIXED_BASE_ROBOTS)  # the joint-space reference is fixed-base
def test_gravity_torque_holds_the_robot_at_rest(name):
    robot = robots.load(name)
    ref = RigidBodyReference(robot, perturbed_params(robot))
    pos, _, _ = _sliding_motion(robot, 4, seed=5)
    zero = np.zeros(robot.n_joints)
    for q in pos:
        acc = ref.forward_dynamics(q, zero, ref.gravity_torque(q))
        np.testing.assert_allclose(acc, 0.0, atol=1e-9)
        inertia = ref.joint_inertia(q)
        np.testing.assert_array_equal(inertia, inertia.T)
        assert np.all(np.linalg.eigvalsh(inertia) > 0)


def test_perturbed_reference_differs_from_nominal():
    robot = robots.load("panda")
    q = np.array(robot.default_pose)
    nominal, perturbed = RigidBodyReference(robot), RigidBodyReference(robot, perturbed_params(robot))
    assert not np.allclose(nominal.gravity_torque(q), perturbed.gravity_torque(q))
    # Masses x1.3 and inertias x0.8 on top: the rotational part scales by 1.04, plus armature.
    assert np.all(np.diag(perturbed.joint_inertia(q)) > np.diag(nominal.joint_inertia(q)))


def test_timestep_divisor_refines_the_internal_step():
    robot = robots.load("acrobot")
    fine = PinocchioSimulator(robot, 1, timestep_divisor=4)
    assert fine.refine == 4 and fine.dt == robot.timestep_s / 4
    assert PinocchioSimulator(robot, 1).dt == robot.timestep_s


@pytest.mark.parametrize("profile", ["moderate", "severe"])
def test_proxy_composes_its_payload_once_at_construction(profile):
    """The parent applies plain parameters without dispatching to the proxy's mapping; the proxy
    then adds its payload once: the models equal those after applying nominal again (never
    compounding), and differ from plain Pinocchio models at the same parameters by one point mass."""
    robot = robots.load("panda")
    sim = make_simulator("proxy", robot, 2, PROFILES[profile])
    assert sim.refine > 1 and sim.dt * sim.refine == pytest.approx(robot.timestep_s)
    joints = range(1, sim.model.njoints)
    built = [sim.engine_model(0).inertias[j].mass for j in joints]
    plain = PinocchioSimulator(robot, 2)
    plain.set_params(sim.params)
    without = [plain.engine_model(0).inertias[j].mass for j in joints]
    sim.set_params(ParamBatch.nominal(robot, 2))
    assert built == [sim.engine_model(0).inertias[j].mass for j in joints]
    added = [b - w for b, w in zip(built, without, strict=True) if b != w]
    assert len(added) == 1 and added[0] > 0
