"""The task environment's loop terms act as named (noise, bias, quantisation, jitter), every draw is
keyed by (environment, episode) so pairing survives terminations, and the Panda's flange position
is computed from the measured encoder readings."""

from __future__ import annotations

import numpy as np
import pytest

import robots
from pipeline.env import TaskEnv
from pipeline.sim import UnsupportedParamError, make_simulator
from pipeline.tasks import make_task
from randomization import resolve
from randomization.profiles import LoopTerms, make_profile
from randomization.streams import keyed_normal, keyed_uniform

NONE = resolve("none")
NO_LOOP = LoopTerms()


def _cartpole_env(n=4, loop=NO_LOOP, dr=NONE, seed=3, backend="mujoco"):
    robot = robots.load("cartpole")
    task = make_task("cartpole_swingup", robot)
    profile = make_profile("p") if backend == "proxy" else None
    return TaskEnv(task, make_simulator(backend, robot, n, profile), dr, seed, loop)


def _perturbation(env: TaskEnv) -> np.ndarray:
    """Raw-unit difference between the actor's and the critic's observation terms."""
    noisy, privileged = env.observe()
    return (noisy - privileged[:, : env.contract.obs_dim]) / env.contract.scale()


def test_noise_scale_sets_the_per_step_noise_std():
    """Before: untested. The per-step noise has std noise_scale x each term's noise std, zero mean."""
    env = _cartpole_env(n=256, loop=LoopTerms(noise_scale=2.0))
    std = env.contract.noise_std()
    samples = []
    for _ in range(20):
        samples.append(_perturbation(env))
        env.step(np.zeros((env.n, 1)))
    noise = np.concatenate(samples)
    noisy_columns = std > 0
    np.testing.assert_allclose(noise[:, noisy_columns].std(axis=0), 2.0 * std[noisy_columns], rtol=0.05)
    np.testing.assert_allclose(noise[:, noisy_columns].mean(axis=0), 0.0, atol=0.05 * 2.0 * std.max())
    np.testing.assert_array_equal(noise[:, ~noisy_columns], 0.0)


def test_bias_is_constant_within_an_episode_and_bounded_by_its_scale():
    """Before: untested. With no noise, the perturbation is a per-episode constant in
    [-bias_scale, +bias_scale] x noise std, different across environments."""
    env = _cartpole_env(n=64, loop=LoopTerms(bias_scale=1.5))
    first = _perturbation(env)
    env.step(np.zeros((env.n, 1)))
    alive = env.step_count == 1
    np.testing.assert_allclose(_perturbation(env)[alive], first[alive], atol=1e-12)
    bound = 1.5 * env.contract.noise_std()
    assert np.all(np.abs(first) <= bound + 1e-12)
    assert np.all(np.abs(first).max(axis=0)[bound > 0] > 0.5 * bound[bound > 0])
    assert not np.allclose(first[0], first[1])


def test_quantisation_rounds_the_measured_joint_positions():
    """Before: untested. The cart position the policy sees is a multiple of the encoder resolution."""
    resolution = 0.01
    env = _cartpole_env(n=32, loop=LoopTerms(quantization=resolution))
    for _ in range(5):
        env.step(np.full((env.n, 1), 0.5))
    noisy, privileged = env.observe()
    cart = noisy[:, 0] / env.contract.scale()[0]
    np.testing.assert_allclose(cart / resolution, np.round(cart / resolution), atol=1e-9)
    true = privileged[:, 0] / env.contract.scale()[0]
    assert np.all(np.abs(cart - true) <= resolution / 2 + 1e-12) and np.any(cart != true)


def test_jitter_varies_the_control_period_per_environment():
    """Before: one jitter draw per control step for the whole batch. Now each environment's control
    step lasts decimation + k physics steps, k uniform in [-j, j], drawn per environment."""
    env = _cartpole_env(n=64, loop=LoopTerms(jitter_substeps=2), backend="proxy")
    counts = env._substeps()
    decimation = env.robot.decimation
    assert set(np.unique(counts)) == set(range(decimation - 2, decimation + 3))
    env.step(np.zeros((env.n, 1)))
    assert not np.array_equal(env._substeps(), counts)  # a new draw each control step


def test_jittered_control_steps_last_as_long_as_drawn():
    """An environment whose control step lasts more physics steps moves further under a constant push."""
    env = _cartpole_env(n=64, loop=LoopTerms(jitter_substeps=2), backend="proxy")
    counts = env._substeps()
    velocity = env.state.joint_vel[:, 0].copy()
    env.step(np.full((env.n, 1), 1.0))
    moved = env.state.joint_vel[:, 0] - velocity
    assert np.corrcoef(counts, moved)[0, 1] > 0.9, (counts, moved)


def test_a_termination_changes_no_other_environment_s_draws():
    """Before: each reset drew bias signs from the shared noise stream, so one environment's
    termination shifted every later noise draw of all the others. Now draws are keyed by
    (environment, episode): environment 1's observations are identical whether or not
    environment 0 was reset mid-episode."""
    loop = LoopTerms(noise_scale=1.0, bias_scale=1.0)
    dr = resolve("medium")
    a, b = _cartpole_env(loop=loop, dr=dr), _cartpole_env(loop=loop, dr=dr)
    seen_a, seen_b = [], []
    for t in range(10):
        if t == 3:
            b.reset(np.array([0]))  # environment 0 ends early in one domain only
        for env, seen in ((a, seen_a), (b, seen_b)):
            seen.append(env.observe()[0][1:].copy())
            env.step(np.zeros((env.n, 1)))
    np.testing.assert_array_equal(np.array(seen_a), np.array(seen_b))


def test_draws_are_keyed_and_reproducible():
    env = np.arange(5)
    episode = np.array([0, 0, 1, 2, 0])
    step = np.array([0, 7, 7, 3, 1])
    u = keyed_uniform(9, "noise", env, episode, step, 4)
    np.testing.assert_array_equal(u, keyed_uniform(9, "noise", env, episode, step, 4))
    # a row depends on its own key only
    np.testing.assert_array_equal(u[2:3], keyed_uniform(9, "noise", env[2:3], episode[2:3], step[2:3], 4))
    assert not np.array_equal(u, keyed_uniform(9, "push", env, episode, step, 4))
    assert not np.array_equal(u, keyed_uniform(10, "noise", env, episode, step, 4))
    big = keyed_normal(1, "noise", np.arange(20000), np.zeros(20000), np.zeros(20000), 2)
    assert abs(big.mean()) < 0.02 and abs(big.std() - 1.0) < 0.02
    uniform = keyed_uniform(1, "world", np.arange(20000), np.zeros(20000), np.zeros(20000), 1)
    assert uniform.min() >= 0.0 and uniform.max() < 1.0 and abs(uniform.mean() - 0.5) < 0.01


def test_the_flange_position_is_forward_kinematics_of_the_measured_joints():
    """Before: flange_pos was exact forward kinematics with zero noise, so sensor noise and bias
    skipped the task-relevant signal. Now it is computed from the noisy encoder readings."""
    robot = robots.load("panda")
    task = make_task("panda_reach", robot)
    env = TaskEnv(task, make_simulator("mujoco", robot, 8), NONE, 0, LoopTerms(noise_scale=1.0, bias_scale=1.0))
    noisy, privileged = env.observe()
    contract, scale = env.contract, env.contract.scale()
    names = [t.name for t in contract.observation for _ in range(t.size)]
    q_cols = [i for i, n in enumerate(names) if n == "joint_pos_rel"]
    f_cols = [i for i, n in enumerate(names) if n == "flange_pos"]
    measured = noisy[:, q_cols] / scale[q_cols] + np.array(robot.default_pose)
    np.testing.assert_allclose(noisy[:, f_cols] / scale[f_cols], task.flange(measured), atol=1e-12)
    assert np.abs(noisy[:, f_cols] - privileged[:, f_cols]).max() > 1e-4  # the error reaches the flange


@pytest.mark.parametrize("backend", ["mujoco", "pybullet"])
def test_backends_without_per_environment_stepping_refuse_unequal_jitter(backend):
    """MuJoCo's batch and PyBullet's world step every environment together: per-environment
    control-period jitter is refused by name there instead of being applied to all alike."""
    env = _cartpole_env(n=64, loop=LoopTerms(jitter_substeps=2), backend=backend)
    with pytest.raises(UnsupportedParamError, match="jitter"):
        env.step(np.zeros((env.n, 1)))
