"""Conformance of every backend on every registered robot (and a branched user robot)."""

from __future__ import annotations

import numpy as np
import pytest

import robots
from pipeline.sim import BACKENDS, JointState, make_simulator
from tests.support import ROBOT_NAMES, state_of

N = 3


def _robot(name, request):
    return request.getfixturevalue("tree_robot") if name == "tree" else robots.load(name)


def _random_commands(robot, steps, seed):
    rng = np.random.default_rng(seed)
    idx = robot.actuated_index
    if robot.actuator_kind == "pd":
        return np.array(robot.default_pose)[idx] + rng.uniform(-0.2, 0.2, size=(steps, N, len(idx)))
    return rng.uniform(-0.3, 0.3, size=(steps, N, len(idx))) * np.array(robot.torque_limit)


def _start(robot, seed=0):
    rng = np.random.default_rng(seed)
    pos = np.array(robot.default_pose) + rng.uniform(-0.05, 0.05, size=(N, robot.n_joints))
    return state_of(robot, pos, rng.uniform(-0.1, 0.1, size=(N, robot.n_joints)), rng)


def _run(backend, robot, steps=10, seed=0):
    sim = make_simulator(backend, robot, N)
    sim.reset(_start(robot, seed))
    states = []
    for command in _random_commands(robot, steps, seed):
        sim.step(command)
        states.append(sim.state())
    sim.close()
    return states


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("name", [*ROBOT_NAMES, "tree"])
def test_shapes_finiteness_and_determinism(backend, name, request):
    robot = _robot(name, request)
    first = _run(backend, robot)
    second = _run(backend, robot)
    for a, b in zip(first, second, strict=True):
        assert a.joint_pos.shape == a.joint_vel.shape == (N, robot.n_joints)
        assert np.all(np.isfinite(a.joint_pos)) and np.all(np.isfinite(a.joint_vel))
        np.testing.assert_array_equal(a.joint_pos, b.joint_pos)  # same seed, same bytes
        np.testing.assert_array_equal(a.joint_vel, b.joint_vel)
        assert (a.base is None) == (not robot.floating_base)
        if a.base is not None:
            for field in ("pos_w", "quat_wxyz", "lin_vel_w", "ang_vel_b"):
                np.testing.assert_array_equal(getattr(a.base, field), getattr(b.base, field))
    assert not np.allclose(first[-1].joint_pos, first[0].joint_pos)  # it moved


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("name", [*ROBOT_NAMES, "tree"])
def test_reset_then_state_is_the_canonical_state(backend, name, request):
    robot = _robot(name, request)
    sim = make_simulator(backend, robot, N)
    start = _start(robot, seed=3)
    sim.reset(start)
    state = sim.state()
    np.testing.assert_allclose(state.joint_pos, start.joint_pos, atol=1e-12)
    np.testing.assert_allclose(state.joint_vel, start.joint_vel, atol=1e-12)
    if robot.floating_base:
        for field in ("pos_w", "quat_wxyz", "lin_vel_w", "ang_vel_b"):
            np.testing.assert_allclose(getattr(state.base, field), getattr(start.base, field), atol=1e-9, err_msg=field)
    # Resetting a subset leaves the others alone.
    other = start.take(np.array([0]))
    other = JointState(other.joint_pos + 0.01, other.joint_vel, other.base)
    sim.reset(other, env_ids=[1])
    after = sim.state()
    np.testing.assert_allclose(after.joint_pos[1], other.joint_pos[0], atol=1e-12)
    np.testing.assert_allclose(after.joint_pos[[0, 2]], start.joint_pos[[0, 2]], atol=1e-12)


@pytest.mark.parametrize("name", [*ROBOT_NAMES, "tree"])
def test_backends_agree_step_by_step(name, request):
    """Closed over the same commands, every backend tracks MuJoCo (the joint-order test)."""
    robot = _robot(name, request)
    runs = {b: _run(b, robot, steps=5, seed=1) for b in BACKENDS}
    for backend in ("pybullet", "pinocchio"):
        for ref, other in zip(runs["mujoco"], runs[backend], strict=True):
            np.testing.assert_allclose(other.joint_pos, ref.joint_pos, atol=1e-3)
            if robot.floating_base:  # airborne: no contact model in play, the base must agree too
                np.testing.assert_allclose(other.base.pos_w, ref.base.pos_w, atol=1e-3)
                np.testing.assert_allclose(other.base.quat_wxyz, ref.base.quat_wxyz, atol=1e-3)


@pytest.mark.parametrize("backend", BACKENDS)
def test_torque_command_is_clamped_to_the_limit(backend):
    robot = robots.load("cartpole")
    results = []
    for force in (30.0, 300.0):  # the limit, and ten times the limit
        sim = make_simulator(backend, robot, 1)
        sim.reset(JointState(np.array([[0.0, 0.0]]), np.zeros((1, 2))))
        sim.step(np.array([[force]]), n_substeps=5)
        results.append(sim.state().joint_vel)
        sim.close()
    np.testing.assert_allclose(results[1], results[0], atol=1e-12)


@pytest.mark.parametrize("backend", BACKENDS)
def test_pd_target_is_held_with_pd_at_the_physics_rate(backend):
    """One control period of PD from rest equals the PD law integrated at every physics step:
    MuJoCo (native actuators) and the others (explicit law) land on the same state."""
    robot = robots.load("panda")
    sim = make_simulator(backend, robot, 1)
    start = JointState(np.array([robot.default_pose]), np.zeros((1, 7)))
    sim.reset(start)
    target = np.array([robot.default_pose]) + 0.1
    sim.step(target)
    moved = sim.state().joint_pos - start.joint_pos
    ref = make_simulator("mujoco", robot, 1)
    ref.reset(start)
    ref.step(target)
    np.testing.assert_allclose(sim.state().joint_pos, ref.state().joint_pos, atol=1e-6)
    assert np.all(moved[0, :4] > 0)  # driven towards the target


@pytest.mark.parametrize("backend", BACKENDS)
def test_continuous_joint_angle_is_unwrapped(backend):
    """Spin the cart-pole's pole through several turns: the canonical angle keeps counting
    (Pinocchio holds it as cos/sin and must unwrap)."""
    robot = robots.load("cartpole")
    sim = make_simulator(backend, robot, 1)
    sim.reset(JointState(np.array([[0.0, 0.0]]), np.array([[0.0, 20.0]])))
    for _ in range(50):
        sim.step(np.zeros((1, 1)))
    angle = sim.state().joint_pos[0, 1]
    assert angle > 4 * np.pi


@pytest.mark.parametrize("backend", BACKENDS)
def test_wrong_shapes_are_refused(backend):
    robot = robots.load("acrobot")
    sim = make_simulator(backend, robot, 2)
    with pytest.raises(ValueError, match="command has shape"):
        sim.step(np.zeros((2, 2)))
    with pytest.raises(ValueError, match="state has shapes"):
        sim.reset(JointState(np.zeros((1, 2)), np.zeros((1, 2))))


@pytest.mark.parametrize("backend", ["pinocchio", "proxy"])
def test_per_environment_substeps_step_each_environment_for_its_own_count(backend):
    """``step(command, n_substeps)`` with one count per environment (control-period jitter) steps
    environment i exactly as a lone step of n_substeps[i] would. Catches a backend that takes only
    one count for all (HEAD: an array of counts raised a numpy truth-value error)."""
    robot = robots.load("cartpole")
    counts = np.array([7, 10, 13])
    command = _random_commands(robot, 1, 0)[0]
    sim = make_simulator(backend, robot, N)
    sim.reset(_start(robot))
    sim.step(command, counts)
    for i, count in enumerate(counts):
        alone = make_simulator(backend, robot, N)
        alone.reset(_start(robot))
        alone.step(command, int(count))
        np.testing.assert_array_equal(sim.state().joint_pos[i], alone.state().joint_pos[i])
