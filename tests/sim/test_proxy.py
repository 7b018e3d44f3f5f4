"""The reality proxy: nominal reproduces MuJoCo, and each profile term changes the dynamics the
way it says."""

from __future__ import annotations

import numpy as np
import pytest

import robots
from pipeline.rollout import run_episodes
from pipeline.sim import JointState, make_simulator
from pipeline.tasks import make_task
from randomization import ParamBatch, ParamError
from randomization.distributions import resolve
from randomization.profiles import PROFILES, RealityProfile, make_profile
from tests.support import FIXED_BASE_ROBOTS

NOMINAL = PROFILES["nominal"]


def _proxy(robot, world, n=1):
    """The proxy at a whole profile: it applies the physics and proxy terms itself."""
    return make_simulator("proxy", robot, n, world)


# Legged robots: contact models differ by design; the conformance suite compares them.
@pytest.mark.parametrize("name", FIXED_BASE_ROBOTS)
def test_nominal_profile_reproduces_mujoco(name):
    robot = robots.load(name)
    start = JointState(np.array([robot.default_pose]) + 0.05, np.full((1, robot.n_joints), 0.1))
    command = (
        np.array(robot.default_pose)[robot.actuated_index][None]
        if robot.actuator_kind == "pd"
        else np.full((1, len(robot.actuated)), 0.5)
    )
    trajectories = []
    for sim in (make_simulator("mujoco", robot, 1), _proxy(robot, NOMINAL)):
        sim.reset(start)
        for _ in range(50):
            sim.step(command)
        trajectories.append(sim.state().joint_pos)
    np.testing.assert_allclose(trajectories[1], trajectories[0], atol=1e-6)


def _gravity_torque(robot, profile, pose):
    """Torque at the joints that holds ``pose`` at rest: the inverse dynamics with zero velocity."""
    sim = _proxy(robot, profile)
    acc = sim.forward_dynamics(JointState(pose[None], np.zeros((1, robot.n_joints))), np.zeros((1, robot.n_joints)))
    inertia = sim.joint_inertia(pose)
    return -(inertia @ acc[0])


@pytest.mark.parametrize(
    ("offset", "r_shoulder", "r_elbow"),
    [(None, 2.0, 1.0), ((0.0, 0.0, 0.0), 1.5, 0.5), ((0.0, 0.0, -0.25), 1.25, 0.25)],
)
def test_payload_increases_gravity_torque_by_m_g_r(offset, r_shoulder, r_elbow):
    """A payload of mass m at horizontal distance r from a joint adds m g r to its gravity torque.
    By default it sits at twice the forearm's COM distance from the elbow (1 m, COM at 0.5 m): a
    payload at the COM (the old default) adds no moment about the COM and barely acts."""
    robot = robots.load("acrobot")
    pose = np.array([np.pi / 2, 0.0])  # both links horizontal along +x
    base = _gravity_torque(robot, NOMINAL, pose)
    terms = {} if offset is None else {"payload_offset_m": list(offset)}
    payload = make_profile("p", payload_mass_fraction=0.5, payload_link="forearm", **terms)
    loaded = _gravity_torque(robot, payload, pose)
    m = 0.5 * 1.0  # half the forearm's 1 kg
    # Gravity pulls the horizontal arm down, a positive torque about +y; holding it takes -m g r.
    assert loaded[0] - base[0] == pytest.approx(-m * 9.81 * r_shoulder, rel=1e-9)
    assert loaded[1] - base[1] == pytest.approx(-m * 9.81 * r_elbow, rel=1e-9)


@pytest.mark.parametrize("k", [0, 1, 2, 3])
def test_latency_delays_the_response_by_exactly_k_control_steps(k):
    robot = robots.load("cartpole")
    task = make_task("cartpole_swingup", robot)
    world = make_profile("lat", latency_steps=k)
    kicks = []

    calls = {"t": 0}

    def policy(obs):
        action = np.full((obs.shape[0], 1), 1.0 if calls["t"] == 0 else 0.0)
        calls["t"] += 1
        return action

    from pipeline.env import TaskEnv

    env = TaskEnv(task, _proxy(robot, world), resolve("none"), seed=0, loop=world.loop)
    obs, _ = env.observe()
    v0 = env.state.joint_vel[0, 0]
    for _ in range(k + 3):
        env.step(policy(obs))
        kicks.append(abs(env.state.joint_vel[0, 0] - v0) > 0.1)
    assert kicks.index(True) == k


def test_friction_dissipates_energy_and_sticks_without_chatter():
    robot = robots.load("acrobot")
    start = JointState(np.array([[np.pi + 0.5, 0.0]]), np.zeros((1, 2)))

    def energy_after(profile, steps=100):
        sim = _proxy(robot, profile)
        sim.reset(start)
        velocities = []
        for _ in range(steps):
            sim.step(np.zeros((1, 1)))
            velocities.append(sim.state().joint_vel[0].copy())
        return sim, np.array(velocities)

    _, free = energy_after(NOMINAL)
    sticky = make_profile("f", coulomb_friction=0.5, stiction_ratio=2.0)
    _, rubbed = energy_after(sticky)
    assert np.abs(rubbed[-20:]).max() < np.abs(free[-20:]).max()
    strong = make_profile("s", coulomb_friction=20.0)
    _, stuck = energy_after(strong, steps=20)
    assert np.abs(stuck).max() < 1e-6  # held at rest: no chatter


def test_motor_lag_and_torque_speed_limit_reduce_the_applied_torque():
    robot = robots.load("cartpole")
    start = JointState(np.array([[0.0, np.pi]]), np.zeros((1, 2)))
    speeds = {}
    for label, profile in {
        "ideal": NOMINAL,
        "lag": make_profile("lag", motor_time_constant_s=0.05),
        "speed": make_profile("speed", torque_speed_limit=0.05),
    }.items():
        sim = _proxy(robot, profile)
        sim.reset(start)
        sim.step(np.array([[30.0]]), n_substeps=50)
        speeds[label] = sim.state().joint_vel[0, 0]
    assert 0 < speeds["lag"] < speeds["ideal"] and 0 < speeds["speed"] < speeds["ideal"]
    assert speeds["speed"] <= 0.05 * 20.0 + 1e-9  # can never exceed the knee speed (0.05 x 20 m/s)


def test_profiles_are_data_and_bad_values_name_the_key():
    for profile in PROFILES.values():
        assert RealityProfile.from_dict(profile.to_dict()) == profile
    with pytest.raises(ParamError, match="profile.x.mass_errr: unknown key"):
        RealityProfile.from_dict({"name": "x", "mass_errr": 0.1})
    with pytest.raises(ParamError, match="profile.x.coulomb_friction: must be >= 0"):
        RealityProfile.from_dict({"name": "x", "coulomb_friction": -1.0})
    with pytest.raises(ParamError, match="profile.x.latency_steps: must be an integer"):
        RealityProfile.from_dict({"name": "x", "latency_steps": 1.5})


@pytest.mark.parametrize("backend", ["mujoco", "proxy"])
def test_divergence_ends_the_episode_and_the_run_goes_on(backend):
    """A blow-up injected into one environment mid-episode (its state turns NaN) ends that
    episode as diverged; the other episodes run to their end."""
    robot = robots.load("cartpole")
    task = make_task("cartpole_swingup", robot)
    sim = make_simulator(backend, robot, 4)
    calls = {"t": 0}

    def policy(obs):
        calls["t"] += 1
        if calls["t"] == 5:
            if backend == "mujoco":
                sim._qvel[1] = np.nan
            else:
                sim._v[1] = np.nan
        return np.zeros((obs.shape[0], 1))

    results = run_episodes(task, sim, resolve("none"), 0, policy)
    assert list(results["termination"]) == ["time_out", "diverged", "time_out", "time_out"]
    assert results["length"][1] == 5 and results["length"][0] == task.episode_steps


def test_episodes_pair_across_domains():
    """The same seed gives the same initial states and goals in every domain."""
    robot = robots.load("panda")
    task = make_task("panda_reach", robot)
    from pipeline.env import TaskEnv

    starts = []
    for backend, dr in (
        ("mujoco", resolve("none")),
        ("mujoco", resolve("high")),
        ("pybullet", resolve("none")),
        ("proxy", resolve("none")),
    ):
        env = TaskEnv(
            task, make_simulator(backend, robot, 5, PROFILES["severe"] if backend == "proxy" else None), dr, seed=7
        )
        starts.append((env.state.joint_pos.copy(), env.goal.copy()))
    for pos, goal in starts[1:]:
        np.testing.assert_allclose(pos, starts[0][0], atol=1e-12)
        np.testing.assert_array_equal(goal, starts[0][1])


@pytest.mark.parametrize("name", robots.available())
def test_a_proxy_built_from_a_profile_is_the_whole_profile(name):
    """No half profiles: the proxy applies the physics terms itself, at construction and on top of
    every set_params, so its parameters in effect are the profile's whatever the caller sets."""
    robot = robots.load(name)
    severe = PROFILES["severe"]
    sim = make_simulator("proxy", robot, 2, severe)
    expected = severe.physics.compose(ParamBatch.nominal(robot, 2))
    for _ in range(2):
        for field in ("link_mass_scale", "joint_friction_delta", "pd_gain_scale", "torque_limit_scale"):
            np.testing.assert_array_equal(getattr(sim.params, field), getattr(expected, field))
        sim.set_params(ParamBatch.nominal(robot, 2))  # relative to the training nominal: the profile stays


def test_the_proxy_world_without_proxy_terms_is_pinocchio_at_the_physics_terms():
    robot = robots.load("panda")
    world = make_profile("physics-only", mass_error=0.2, viscous_damping=0.05, pd_gain_error=-0.2)
    proxy = make_simulator("proxy", robot, 1, world)
    pinocchio = make_simulator("pinocchio", robot, 1)
    pinocchio.set_params(world.physics.compose(ParamBatch.nominal(robot, 1)))
    start = JointState(np.array([robot.default_pose]) + 0.1, np.zeros((1, robot.n_joints)))
    command = np.array(robot.default_pose)[robot.actuated_index][None] + 0.3
    for sim in (proxy, pinocchio):
        sim.reset(start)
        for _ in range(20):
            sim.step(command)
    np.testing.assert_array_equal(proxy.state().joint_pos, pinocchio.state().joint_pos)
