"""MuJoCo's actuator dynamics (``ParamBatch.motor_time_constant_s`` / ``torque_speed_limit``): the lag
and the torque-speed limit act as the proxy's motor does, per environment, and neutral values leave
the model and its episodes as they were (``mujoco_backend``, "Actuator dynamics")."""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pytest

import robots
from pipeline.env import TaskEnv
from pipeline.sim import make_simulator
from pipeline.sim.base import JointState, UnsupportedParamError
from pipeline.sim.mjcf import build_model
from pipeline.sim.terrain import TileGround
from pipeline.tasks import make_task
from randomization import PARAM_FIELDS, PRESETS, ParamBatch
from randomization.distributions import Range
from randomization.profiles import make_profile

CARTPOLE = robots.load("cartpole")
PANDA = robots.load("panda")


def motor_params(robot, time_constant_s, speed_limit=0.0) -> ParamBatch:
    """Nominal parameters with per-environment actuator dynamics ((N,) each, every actuator alike)."""
    time_constant_s = np.atleast_1d(np.asarray(time_constant_s, dtype=float))
    n = len(time_constant_s)
    params = ParamBatch.nominal(robot, n)
    params.motor_time_constant_s[:] = time_constant_s[:, None]
    params.torque_speed_limit[:] = np.broadcast_to(speed_limit, (n,))[:, None]
    return params


def at_rest(robot, n: int, joint_vel=None) -> JointState:
    pos = np.tile(np.array(robot.default_pose, dtype=float), (n, 1))
    vel = np.zeros_like(pos) if joint_vel is None else np.asarray(joint_vel, dtype=float)
    return JointState(pos, vel)


def applied_forces(sim, command, steps: int) -> tuple[np.ndarray, list[JointState]]:
    """(steps, N, A) actuator forces, one physics step per call, and the state each step started from."""
    force = sim.batch.bind("actuator_force")  # refreshed by every later call (mujoco.batch)
    forces, states = [], []
    for _ in range(steps):
        states.append(sim.state())
        sim.step(command, n_substeps=1)
        forces.append(force[:, sim._act_ids].copy())
    return np.array(forces), states


def test_lagged_torque_follows_a_first_order_step_response_per_environment():
    tc = np.array([0.0, 0.01, 0.05])
    sim = make_simulator("mujoco", CARTPOLE, 3)
    sim.set_params(motor_params(CARTPOLE, tc))
    sim.reset(at_rest(CARTPOLE, 3))
    forces, _ = applied_forces(sim, np.full((3, 1), 10.0), 40)
    t = (np.arange(40) + 1) * CARTPOLE.timestep_s  # actearly: step k applies the lag at its end
    expected = np.stack([np.full(40, 10.0), *(10.0 * (1 - np.exp(-t / c)) for c in tc[1:])], axis=1)
    np.testing.assert_allclose(forces[:, :, 0], expected, rtol=0, atol=1e-9)
    # The sampled time constant, read back: 63 % of the step after tc.
    k = int(round(0.05 / CARTPOLE.timestep_s)) - 1
    assert forces[k, 2, 0] == pytest.approx(10.0 * (1 - np.exp(-1)), abs=1e-9)


def test_a_control_step_of_a_lagged_torque_robot_is_its_physics_steps():
    """A torque robot without a torque-speed limit takes its control step in one batch call: the
    same states as physics step by physics step."""
    sims = [make_simulator("mujoco", CARTPOLE, 2) for _ in range(2)]
    for sim in sims:
        sim.set_params(motor_params(CARTPOLE, [0.01, 0.04]))
        sim.reset(at_rest(CARTPOLE, 2))
    command = np.array([[12.0], [-40.0]])  # the second beyond the 30 N limit
    for _ in range(5):
        sims[0].step(command)
        for _ in range(CARTPOLE.decimation):
            sims[1].step(command, n_substeps=1)
    np.testing.assert_array_equal(sims[0].state().joint_pos, sims[1].state().joint_pos)
    np.testing.assert_array_equal(sims[0].state().joint_vel, sims[1].state().joint_vel)


def test_reset_clears_the_lag_state():
    sim = make_simulator("mujoco", CARTPOLE, 1)
    sim.set_params(motor_params(CARTPOLE, [0.02]))
    sim.reset(at_rest(CARTPOLE, 1))
    applied_forces(sim, np.full((1, 1), 20.0), 30)
    sim.reset(at_rest(CARTPOLE, 1))
    forces, _ = applied_forces(sim, np.full((1, 1), 20.0), 1)
    assert forces[0, 0, 0] == pytest.approx(20.0 * (1 - np.exp(-CARTPOLE.timestep_s / 0.02)), abs=1e-9)


def test_the_lag_acts_on_the_pd_torque_not_on_the_target():
    """Each step's force is the lag of the saturated PD torque at the state the step starts from
    (the proxy's motor): a filter on a native PD actuator's target would not satisfy this."""
    tc = 0.02
    sim = make_simulator("mujoco", PANDA, 1)
    sim.set_params(motor_params(PANDA, [tc]))
    sim.reset(at_rest(PANDA, 1))
    target = np.array(PANDA.default_pose)[None, PANDA.actuated_index] + 0.3
    forces, states = applied_forces(sim, target, 60)
    alpha = 1 - np.exp(-PANDA.timestep_s / tc)
    kp, kd, limit = np.array(PANDA.kp), np.array(PANDA.kd), np.array(PANDA.torque_limit)
    motor = np.zeros(len(PANDA.actuated))
    for k, state in enumerate(states):
        q, v = state.joint_pos[0, PANDA.actuated_index], state.joint_vel[0, PANDA.actuated_index]
        motor = motor + alpha * (np.clip(kp * (target[0] - q) - kd * v, -limit, limit) - motor)
        np.testing.assert_allclose(forces[k, 0], motor, rtol=1e-9, atol=1e-9, err_msg=f"step {k}")
    # And it is not the PD torque itself: early on the lag holds it well below.
    first = np.clip(kp * (target[0] - states[0].joint_pos[0, PANDA.actuated_index]), -limit, limit)
    assert np.all(np.abs(forces[0, 0]) < 0.2 * np.abs(first))


def test_torque_speed_limit_caps_the_driving_torque_at_speed():
    """Cart at +2.5 m/s, v0 = 0.25 x 20 m/s = 5 m/s: a full push gets T (1 - v / v0) = 15 N of 30;
    braking keeps the full -30 N; beyond v0 the motor brakes whatever the command."""
    assert CARTPOLE.joints[CARTPOLE.actuated_index[0]].velocity_limit == 20.0
    sim = make_simulator("mujoco", CARTPOLE, 3)
    sim.set_params(motor_params(CARTPOLE, [0.0, 0.0, 0.0], speed_limit=0.25))
    speed = np.array([2.5, 2.5, 7.5])
    vel = np.zeros((3, CARTPOLE.n_joints))
    vel[:, CARTPOLE.actuated_index[0]] = speed
    sim.reset(at_rest(CARTPOLE, 3, vel))
    forces, states = applied_forces(sim, np.array([[100.0], [-100.0], [100.0]]), 1)
    v = states[0].joint_vel[:, CARTPOLE.actuated_index[0]]
    np.testing.assert_allclose(forces[0, :, 0], [30 * (1 - v[0] / 5), -30.0, 30 * (1 - v[2] / 5)], atol=1e-9)
    assert forces[0, 0, 0] == pytest.approx(15.0, abs=1e-6) and forces[0, 2, 0] < 0
    # Moving the other way, the mirror image.
    sim.reset(at_rest(CARTPOLE, 3, -vel))
    forces, _ = applied_forces(sim, np.array([[-100.0], [100.0], [-100.0]]), 1)
    np.testing.assert_allclose(forces[0, :, 0], [-15.0, 30.0, 15.0], atol=1e-6)


def _trajectory(sim, robot, target, steps=25) -> np.ndarray:
    sim.reset(at_rest(robot, 1))
    out = []
    for _ in range(steps):
        sim.step(target)
        out.append(sim.state().joint_pos.copy())
    return np.array(out)


@pytest.mark.parametrize(("tc", "speed_limit", "tolerance"), [(0.02, 0.0, 5e-3), (0.0, 1.0, 1e-12), (0.02, 1.0, 5e-3)])
def test_mujoco_motor_reaches_the_proxy_motor(tc, speed_limit, tolerance):
    """The Panda under a PD step (0.5 s): MuJoCo with the actuator dynamics follows the proxy with
    the same profile terms (the torque-speed limit to round-off, the lag within its discretisation:
    exact against the proxy's backward Euler), far closer than MuJoCo without them."""
    target = np.array(PANDA.default_pose)[None, PANDA.actuated_index] + 0.3
    profile = make_profile("motor", motor_time_constant_s=tc, torque_speed_limit=speed_limit)
    proxy = _trajectory(make_simulator("proxy", PANDA, 1, profile=profile), PANDA, target)
    lagged = make_simulator("mujoco", PANDA, 1)
    lagged.set_params(motor_params(PANDA, [tc], speed_limit))
    with_terms = np.abs(_trajectory(lagged, PANDA, target) - proxy).max()
    without = np.abs(_trajectory(make_simulator("mujoco", PANDA, 1), PANDA, target) - proxy).max()
    assert with_terms < tolerance
    assert without > 5 * max(with_terms, tolerance)


def _model_bytes(model: mujoco.MjModel) -> bytes:
    buffer = np.zeros(mujoco.mj_sizeModel(model), dtype=np.uint8)
    mujoco.mj_saveModel(model, None, buffer)
    return buffer.tobytes()


def test_neutral_actuator_dynamics_leave_the_model_as_it_was():
    """A DR level without actuator ranges (every preset) never builds the lagged motors: the model
    stays the native one (no activations), byte for byte, through many episodes' parameters."""
    robot = PANDA
    task = make_task("panda_reach", robot)
    sim = make_simulator("mujoco", robot, 4)
    env = TaskEnv(task, sim, PRESETS["medium"], seed=3)
    env.reset(np.arange(4))
    assert not sim.motor_dynamics and sim.model.na == 0
    assert _model_bytes(sim.model) == _model_bytes(build_model(robot))
    assert np.all(sim.params.motor_time_constant_s == 0) and np.all(sim.params.torque_speed_limit == 0)


def test_episodes_without_actuator_ranges_are_untouched_by_them():
    """The same seed and level with and without actuator ranges: the physical draws, latency, noise
    and bias -- everything but the motor -- are the same (the actuator draws come from a child
    generator, randomization.distributions), and without them the episode is the native one."""
    robot, n = CARTPOLE, 4
    task = make_task("cartpole_swingup", robot)
    low = PRESETS["low"]
    with_motor = dataclasses.replace(low, motor_time_constant_s=Range(0.01, 0.03))
    envs = [TaskEnv(task, make_simulator("mujoco", robot, n), dr, seed=5) for dr in (low, with_motor)]
    for name in PARAM_FIELDS:
        np.testing.assert_array_equal(getattr(envs[0].sim.params, name), getattr(envs[1].sim.params, name))
    np.testing.assert_array_equal(envs[0].latency, envs[1].latency)
    np.testing.assert_array_equal(envs[0].obs_bias, envs[1].obs_bias)
    np.testing.assert_array_equal(envs[0].noise_scale, envs[1].noise_scale)
    tc = envs[1].sim.params.motor_time_constant_s
    assert envs[1].sim.motor_dynamics and np.all((tc >= 0.01) & (tc <= 0.03))
    assert not envs[0].sim.motor_dynamics
    # The lag changes the episode (the motor is really there) ...
    actions = np.random.default_rng(0).uniform(-1, 1, (30, n, 1))
    obs = [[env.step(a).obs for a in actions] for env in envs]
    assert not np.allclose(obs[0][-1], obs[1][-1])


def test_the_motor_survives_a_rebuild_of_the_world():
    go1 = robots.load("go1")
    sim = make_simulator("mujoco", go1, 2)
    sim.set_params(motor_params(go1, [0.01, 0.03], [0.0, 1.5]))
    sim.set_uneven_ground(TileGround(0.25, 0.01))
    assert sim.motor_dynamics and sim.model.na == len(go1.actuated)
    np.testing.assert_array_equal(sim.batch.expand("actuator_dynprm")[:, sim._act_ids, 0], [[0.01] * 12, [0.03] * 12])
    assert np.isinf(sim._zero_torque_speed[0]).all() and np.isfinite(sim._zero_torque_speed[1]).all()


@pytest.mark.parametrize("backend", ["pybullet", "pinocchio"])
def test_backends_without_actuator_dynamics_refuse_them_by_name_and_accept_neutral(backend):
    sim = make_simulator(backend, CARTPOLE, 1)
    try:
        sim.set_params(motor_params(CARTPOLE, [0.0]))  # neutral: accepted
        with pytest.raises(UnsupportedParamError, match="motor_time_constant_s, torque_speed_limit"):
            sim.set_params(motor_params(CARTPOLE, [0.01], 1.0))
    finally:
        sim.close()


def test_the_proxy_keeps_its_own_motor():
    """The proxy takes lag and torque-speed limit from its profile; a ParamBatch's are not its own."""
    sim = make_simulator("proxy", CARTPOLE, 1, profile=make_profile("p", motor_time_constant_s=0.02))
    sim.set_params(motor_params(CARTPOLE, [0.05], 1.0))
    assert sim.params.non_nominal() == () and sim.profile.proxy.motor_time_constant_s == 0.02
