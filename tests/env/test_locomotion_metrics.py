"""Locomotion's evaluation metrics: foot slip from the canonical state (zero for a foot that sticks,
rolling or not; the distance a sliding foot covers), falls, distance and energy per metre, computed
only when the environment is asked (training pays nothing)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pinocchio as pin
import pytest

import robots
from pipeline.env import TaskEnv
from pipeline.rollout import run_episodes
from pipeline.sim import JointState, make_simulator
from pipeline.sim.base import BaseState
from pipeline.sim.standing import stand_start, stand_targets
from pipeline.tasks.locomotion import EVALUATION_METRICS, MIN_DISTANCE_M, FootSlip, QuadrupedVelocity
from randomization import ParamBatch, resolve
from tests.support import LEGGED_ROBOTS

NONE = resolve("none")


class _OneSecond(QuadrupedVelocity):
    episode_length_s = 1.0


def _random_states(robot, n: int, seed: int = 0) -> JointState:
    rng = np.random.default_rng(seed)
    quat = rng.normal(size=(n, 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    base = BaseState(rng.normal(size=(n, 3)), quat, rng.normal(size=(n, 3)), rng.normal(size=(n, 3)))
    joints = np.array(robot.default_pose) + rng.normal(0.0, 0.3, (n, robot.n_joints))
    return JointState(joints, rng.normal(size=(n, robot.n_joints)), base)


@pytest.mark.parametrize("name", LEGGED_ROBOTS)
def test_slip_speed_is_the_velocity_of_the_spheres_bottom_material_point(name):
    """Against finite differences of the body-fixed point at the bottom of each foot sphere (so a
    sphere rolling without sliding reads 0, which the lowest point's own motion would not)."""
    robot = robots.load(name)
    slip = FootSlip(robot)
    state = _random_states(robot, 3)
    speed = slip.speed_m_per_s(state)
    lay, model = slip.layout, slip.layout.model
    data = model.createData()
    base_q, base_v = lay.base_to_pin(state.base)
    dt = 1e-7
    for i in range(state.num_envs):
        q = lay.to_pin_q(state.joint_pos[i], base_q[i])
        v = lay.to_pin_v(state.joint_vel[i], base_v[i])
        pin.framesForwardKinematics(model, data, q)
        frames = [pin.SE3(data.oMf[f]) for f in lay.foot_frames]
        bottom = [m.rotation.T @ np.array([0.0, 0.0, -r]) for m, r in zip(frames, lay.foot_radius_m, strict=True)]
        pin.framesForwardKinematics(model, data, pin.integrate(model, q, v * dt))
        for k, f in enumerate(lay.foot_frames):
            moved = (data.oMf[f].act(bottom[k]) - frames[k].act(bottom[k])) / dt
            assert speed[i, k] == pytest.approx(np.hypot(*moved[:2]), rel=1e-5, abs=1e-6)


def _stance_env(name: str, backend: str) -> tuple[TaskEnv, np.ndarray]:
    """Two robots in the stand pose on the ground with zero commands, and the action that holds the
    stance (``stand_targets``: PD plus the gravity feedforward, no sag): env 0 on mu 2 at rest, env 1
    on mu 0.05 thrown forward at 1 m/s."""
    robot = robots.load(name)
    env = TaskEnv(_OneSecond(robot), make_simulator(backend, robot, 2), NONE, seed=3, slow_metrics=True)
    scale = np.array([[2.0], [0.05]]) / robot.ground_friction * np.ones((2, len(robot.feet)))
    env.sim.set_params(dataclasses.replace(ParamBatch.nominal(robot, 2), foot_friction_scale=scale))
    start = stand_start(robot, 2)
    thrown = dataclasses.replace(start.base, lin_vel_w=np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]))
    env.sim.reset(JointState(start.joint_pos, start.joint_vel, thrown))
    env.state = env.sim.state()
    env.goal[:] = 0.0
    action_scale, offset = env.task.action_scale_offset()
    return env, np.tile((stand_targets(robot) - offset) / action_scale, (2, 1))


@pytest.mark.parametrize("backend", ["mujoco", "pybullet", "proxy"])
@pytest.mark.parametrize("name", LEGGED_ROBOTS)
def test_no_slip_standing_on_high_friction_and_metres_of_it_sliding_on_ice(name, backend):
    """Measured on the Go1 over 1 s: standing 4e-5 m (MuJoCo's soft contacts creep), 4e-6 m
    (PyBullet), 1e-7 m (the proxy's rigid contacts); sliding 2.93 m in all three. (The zero action
    instead sags 9 cm into the PD stance and its feet creep 2 cm in MuJoCo: a real slip.)"""
    env, hold = _stance_env(name, backend)
    for _ in range(env.task.episode_steps):
        result = env.step(hold)
    episodes = result.episodes
    assert list(episodes["env"]) == [0, 1] and list(episodes["length"]) == [env.task.episode_steps] * 2
    slip_m = env.task.episode_metrics(dict(episodes, termination=np.array(["time_out"] * 2)))["foot_slip_m"]
    assert slip_m[0] < 1e-3
    # Four feet sliding out from 1 m/s at about mu g = 0.5 m/s^2: ~0.75 m each over the second.
    assert slip_m[1] > 2.0


def test_slow_metrics_are_computed_only_when_asked():
    robot = robots.load("go1")
    task = _OneSecond(robot)
    quiet = TaskEnv(task, make_simulator("mujoco", robot, 1), NONE, seed=0)
    result = quiet.step(np.zeros((1, quiet.contract.num_actions)))
    assert task._slip is None  # no forward-kinematics model was even built
    assert "metric/foot_slip_speed_m_per_s" not in result.episodes
    assert set(quiet._metric_sums) == set(task.metric_names)


class _TippedOrThrown(_OneSecond):
    """Starts about half the episodes tipped past the fall tilt (they fall at once), the others thrown
    forward at 0.6 m/s (they travel)."""

    def sample_start(self, n, rng):
        start, goal = super().sample_start(n, rng)
        base = start.base
        if rng.uniform() < 0.5:
            quat = np.tile([np.cos(0.6), np.sin(0.6), 0.0, 0.0], (n, 1))  # 1.2 rad about x
            base = dataclasses.replace(base, quat_wxyz=quat)
        else:
            base = dataclasses.replace(base, lin_vel_w=np.tile([0.6, 0.0, 0.0], (n, 1)))
        return JointState(start.joint_pos, start.joint_vel, base), goal


def _gait(num_actions: int):
    """An open-loop trot-like policy: every joint swings at 2 Hz, diagonal legs in phase."""
    phase = np.tile([0.0, 0.0, 0.0, np.pi, np.pi, np.pi], num_actions // 6 + 1)[:num_actions]
    clock = iter(range(10**9))
    return lambda obs: np.tile(0.6 * np.sin(2 * np.pi * 2.0 * next(clock) * 0.02 + phase), (obs.shape[0], 1))


@pytest.mark.parametrize("name", LEGGED_ROBOTS)
def test_falls_match_terminations_and_energy_per_metre_is_positive_for_motion(name):
    robot = robots.load(name)
    task = _TippedOrThrown(robot)
    results = run_episodes(
        task, make_simulator("mujoco", robot, 6), NONE, 11, _gait(len(robot.actuated)), slow_metrics=True
    )
    values = task.episode_metrics(results)
    assert set(values) == {m.name for m in EVALUATION_METRICS}
    fell = values["fell"]
    np.testing.assert_array_equal(fell, results["termination"] == "failure")
    assert 0 < fell.sum() < len(fell)
    np.testing.assert_array_equal(results["length"][fell], 1)  # tipped past 1 rad: failed at the first step
    moved = ~fell
    assert np.all(values["distance_m"][moved] >= MIN_DISTANCE_M)
    assert np.all(np.isfinite(values["energy_per_m_j_per_m"][moved]))
    assert np.all(values["energy_per_m_j_per_m"][moved] > 0)
    np.testing.assert_allclose(
        values["energy_per_m_j_per_m"][moved], values["energy_j"][moved] / values["distance_m"][moved]
    )
    assert np.all(np.isnan(values["energy_per_m_j_per_m"][values["distance_m"] < MIN_DISTANCE_M]))
    for name_ in ("lin_vel_error_m_per_s", "yaw_rate_error_rad_per_s", "foot_slip_m", "distance_m", "energy_j"):
        assert np.all(np.isfinite(values[name_])) and np.all(values[name_] >= 0)
