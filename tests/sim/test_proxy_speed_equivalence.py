"""The fixed-base Pinocchio step is batched over environments for speed (issue 13, item 5) without
changing a single number: the committed regression baselines were made by the one-environment-at-a-
time code. These tests hold that code as the reference, written out here, and compare bit for bit:

- the batched Coulomb friction solve (``coulomb_friction_torque``) against the per-environment
  slide / stick / projected Gauss-Seidel solve it replaces, on sliding, sticking and mixed
  stick/slip states (to 1e-12, and exactly), whatever else is in the batch;
- the batched step against the per-environment loop of Pinocchio calls, at every profile, with
  control-period jitter, resets, pushes, joint limits and randomised parameters;
- an environment's trajectory does not depend on which, or how many, environments share its batch.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pinocchio as pin
import pytest

import robots
from pipeline.sim import JointState, make_simulator
from pipeline.sim.pinocchio_backend import coulomb_friction_torque
from randomization import ParamBatch
from randomization.distributions import resolve
from randomization.profiles import PROFILES
from tests.support import FIXED_BASE_ROBOTS

# --- the per-environment reference (the code the baselines were made with)


def reference_friction(minv: np.ndarray, v_free: np.ndarray, bound: np.ndarray, dt: float) -> np.ndarray:
    """One environment's Coulomb friction torque: -F sign(v) while every joint slides, the torques
    that stop them while every one sticks, else projected Gauss-Seidel from those clipped."""
    tau = -bound * np.sign(v_free)
    v_next = v_free + dt * (minv @ tau)
    if np.all((np.sign(v_next) == np.sign(v_free)) | (bound == 0.0)):
        return tau
    f = bound > 0
    stick = np.zeros_like(tau)
    stick[f] = np.linalg.solve(minv[np.ix_(f, f)], -v_free[f] / dt)
    if np.all(np.abs(stick[f]) <= bound[f]):
        return stick
    tau = np.clip(stick, -bound, bound)
    for _ in range(100):
        previous = tau.copy()
        for j in np.flatnonzero(bound):
            v_j = v_free[j] + dt * (minv[j] @ tau)
            tau[j] = min(max(tau[j] - v_j / (dt * minv[j, j]), -bound[j]), bound[j])
        if np.max(np.abs(tau - previous)) <= 1e-12 * (1.0 + np.max(bound)):
            break
    return tau


def reference_case(minv: np.ndarray, v_free: np.ndarray, bound: np.ndarray, dt: float) -> str:
    """Which branch of ``reference_friction`` answers: slide, stick or mixed."""
    v_next = v_free + dt * (minv @ (-bound * np.sign(v_free)))
    if np.all((np.sign(v_next) == np.sign(v_free)) | (bound == 0.0)):
        return "slide"
    f = bound > 0
    stick = np.linalg.solve(minv[np.ix_(f, f)], -v_free[f] / dt)
    return "stick" if np.all(np.abs(stick) <= bound[f]) else "mixed"


def reference_step(sim, command: np.ndarray, substeps: np.ndarray) -> None:
    """The fixed-base step one environment at a time, as the baselines were made: per environment
    and physics step, the actuator, aba with friction (``_acceleration``), the joint limits and
    pin.integrate."""
    h, nv, vi = sim.dt, sim.model.nv, sim._v_idx
    act_v = vi[sim.robot.actuated_index]
    limited = bool(sim._limited_v.any())
    command_v, pos_v = np.zeros(nv), np.zeros(nv)
    for i in range(sim.num_envs):
        q, v, model = sim._q[i], sim._v[i], sim._models[i]
        command_v[act_v] = command[i]
        pos_v[vi] = sim._angle[i]
        pushed = sim._link_forces is not None and sim._link_forces[i].any()
        for _ in range(substeps[i] * sim.refine):
            fext = None
            if pushed:
                pin.forwardKinematics(model, sim._datas[i], q)
                fext = sim._external_forces(i, sim._datas[i])
            tau = sim._actuator(i, command_v, pos_v, v, h)
            v = v + h * sim._acceleration(i, q, v, tau, h, implicit=True, fext=fext)
            landed = None
            if limited:
                v, landed = sim._limit_velocity(i, q, pos_v, v, h)
            q = pin.integrate(model, q, v * h)
            pos_v = pos_v + h * v
            if landed is not None:
                q, pos_v, v = sim._land(i, q, pos_v, v, landed)
        sim._q[i], sim._v[i], sim._angle[i] = q, v, pos_v[vi]


# --- the friction solve


def _friction_problems(name: str, n: int, seed: int):
    """n friction problems of robot ``name`` at random poses: (M^-1, v_free, bound, dt), built so
    that sliding, sticking and mixed stick/slip states all occur, with exact rests, and with
    frictionless dofs in some environments (different ones in different environments)."""
    robot = robots.load(name)
    sim = make_simulator("proxy", robot, 1, PROFILES["severe"])
    model, data, dt = sim._models[0], sim._datas[0], sim.dt
    rng = np.random.default_rng(seed)
    nv = model.nv
    minv = np.empty((n, nv, nv))
    for k in range(n):
        q = pin.integrate(model, pin.neutral(model), rng.uniform(-2.0, 2.0, nv))
        m = pin.computeMinverse(model, data, q)
        m[np.tril_indices(nv, -1)] = m.T[np.tril_indices(nv, -1)]
        minv[k] = m
    bound = rng.uniform(0.02, 0.5, (n, nv)) * rng.choice([1.0, 2.0], (n, nv))  # stiction doubles some
    bound[n // 2 :: 5, 0] = 0.0  # frictionless dofs: a different pattern from the rest
    bound[n // 2 + 1 :: 7, -1] = 0.0
    # The velocity that torques s * bound would stop: |s| < 1 sticks alone, |s| > 1 slides.
    s = rng.choice([0.3, 0.8, 1.5, 4.0], (n, nv)) * rng.choice([-1.0, 1.0], (n, nv))
    s[: n // 8] *= 10.0  # far from sticking: every joint slides
    s[n // 8 : n // 4] *= 0.1  # every joint sticks
    v_free = -dt * np.einsum("kij,kj->ki", minv, s * bound)
    v_free[rng.random((n, nv)) < 0.05] = 0.0  # exactly at rest
    return minv, v_free, bound, dt


@pytest.mark.parametrize("name", ["cartpole", "acrobot", "panda"])
def test_batched_friction_solve_matches_the_per_environment_solve(name):
    minv, v_free, bound, dt = _friction_problems(name, 160, seed=3)
    cases = [reference_case(minv[k], v_free[k], bound[k], dt) for k in range(len(minv))]
    assert {"slide", "stick", "mixed"} <= set(cases), cases
    reference = np.array([reference_friction(minv[k], v_free[k], bound[k], dt) for k in range(len(minv))])
    batched = coulomb_friction_torque(minv, v_free, bound, dt)
    np.testing.assert_allclose(batched, reference, rtol=0.0, atol=1e-12)
    assert np.array_equal(batched, reference), "the batched friction solve changed bits"
    # Whatever shares the batch: alone, in another order, in small mixed batches.
    order = np.random.default_rng(0).permutation(len(minv))
    assert np.array_equal(coulomb_friction_torque(minv[order], v_free[order], bound[order], dt), reference[order])
    for k in range(0, len(minv), 9):
        alone = coulomb_friction_torque(minv[k : k + 1], v_free[k : k + 1], bound[k : k + 1], dt)
        assert np.array_equal(alone[0], reference[k])
    mixed = np.flatnonzero(np.array(cases) == "mixed")
    assert np.array_equal(coulomb_friction_torque(minv[mixed], v_free[mixed], bound[mixed], dt), reference[mixed])
    # A diverged environment (non-finite velocity) runs every sweep; its batch neighbours are untouched.
    broken = v_free.copy()
    broken[mixed[0]] = np.nan
    expected = reference.copy()
    expected[mixed[0]] = reference_friction(minv[mixed[0]], broken[mixed[0]], bound[mixed[0]], dt)
    assert np.array_equal(coulomb_friction_torque(minv, broken, bound, dt), expected, equal_nan=True)


def test_mixed_stick_slip_torques_solve_the_box_problem():
    """Independently of the reference: in a mixed state each joint either stops (|tau| below its
    bound, v_next = 0) or slides against its friction (tau = -bound sign(v_next))."""
    minv, v_free, bound, dt = _friction_problems("panda", 120, seed=5)
    mixed = [k for k in range(len(minv)) if reference_case(minv[k], v_free[k], bound[k], dt) == "mixed"]
    assert len(mixed) > 10
    tau = coulomb_friction_torque(minv[mixed], v_free[mixed], bound[mixed], dt)
    for t, m, vf, b in zip(tau, minv[mixed], v_free[mixed], bound[mixed], strict=True):
        v_next = vf + dt * (m @ t)
        scale = np.max(np.abs(dt * m @ b)) + 1e-300
        assert np.all(np.abs(t) <= b * (1 + 1e-12))
        inside = np.abs(t) < b * (1 - 1e-9)
        assert np.all(np.abs(v_next[inside]) <= 1e-9 * scale)
        on = (b > 0) & ~inside
        assert np.all(t[on] * v_next[on] <= 1e-9 * scale * b[on])  # friction opposes the motion


# --- the step


def _drive(sims, robot, steps: int, seed: int, params: ParamBatch | None = None) -> list[np.ndarray]:
    """Step every simulator of ``sims`` (the same world each) with the same random commands,
    control-period jitter, resets, pushes and a parameter change (to ``params``, by default a draw
    of the "high" randomisation), asserting after every control step that their states are the same
    bits; returns the states. ``sims``: pairs (simulator, step function)."""
    rng = np.random.default_rng(seed)
    n, nj, idx = sims[0][0].num_envs, robot.n_joints, robot.actuated_index
    default = np.array(robot.default_pose)
    start = JointState(np.tile(default, (n, 1)) + rng.uniform(-0.05, 0.05, (n, nj)), np.zeros((n, nj)))
    start.joint_vel[n // 2 :] = rng.uniform(-0.5, 0.5, (n - n // 2, nj))
    params = resolve("high").sample_params(robot, n, rng) if params is None else params
    for sim, _ in sims:
        sim.reset(start)
    states = []
    for step in range(steps):
        if robot.actuator_kind == "pd":
            command = default[idx] + rng.uniform(-0.3, 0.3, (n, len(idx))) * (10.0 if step % 10 == 9 else 1.0)
        else:
            command = rng.uniform(-1.5, 1.5, (n, len(idx))) * sims[0][0].params.torque_limit(robot)
            command[0] *= 0.01  # small torques: friction holds
        substeps = rng.integers(robot.decimation - 2, robot.decimation + 3, n)
        forces = None
        if step % 6 == 2:
            forces = np.zeros((n, len(robot.link_names), 3))
            forces[::2, -1] = rng.normal(0.0, 10.0, (len(range(0, n, 2)), 3))
        reset_ids = np.array([1, n - 1]) if step == steps // 2 else None
        reset_pos = np.tile(default, (2, 1)) + rng.uniform(-0.1, 0.1, (2, nj))
        for sim, step_fn in sims:
            if step == steps // 3:
                sim.set_params(params)
            if forces is not None:
                sim.apply_link_forces(forces)
            elif step % 6 == 3:
                sim.apply_link_forces(np.zeros((n, len(robot.link_names), 3)))
            step_fn(sim, command, substeps)
            if reset_ids is not None:
                sim.reset(JointState(reset_pos, np.zeros((2, nj))), reset_ids)
        first = sims[0][0].state()
        states.append(np.concatenate([first.joint_pos, first.joint_vel], axis=1))
        for sim, _ in sims[1:]:
            other = sim.state()
            assert np.array_equal(other.joint_pos, first.joint_pos), f"control step {step}: positions differ"
            assert np.array_equal(other.joint_vel, first.joint_vel), f"control step {step}: velocities differ"
    return states


def _batched(sim, command, substeps):
    sim.step(command, substeps)


@pytest.mark.parametrize("profile", ["nominal", "mild", "severe"])
@pytest.mark.parametrize("name", FIXED_BASE_ROBOTS)
def test_batched_step_matches_the_per_environment_step_bit_for_bit(name, profile):
    robot = robots.load(name)
    world = PROFILES[profile]
    sims = [
        (make_simulator("proxy", robot, 4, world), _batched),
        (make_simulator("proxy", robot, 4, world), reference_step),
    ]
    states = _drive(sims, robot, steps=24, seed=11)
    assert np.isfinite(states[-1]).all()
    assert np.array_equal(sims[0][0]._motor, sims[1][0]._motor)


@pytest.mark.parametrize("name", FIXED_BASE_ROBOTS)
def test_plain_pinocchio_step_matches_the_per_environment_step(name):
    """Also with friction but no damping, damping but no friction, neither, and friction on one dof
    only, side by side in one batch (the step's branches: a = a_free + M^-1 tau_f without damping)."""
    robot = robots.load(name)
    n = 5
    params = ParamBatch.nominal(robot, n)
    friction, damping = params.joint_friction_delta.copy(), params.joint_damping_delta.copy()
    nominal_damping = np.array([j.damping for j in robot.joints])
    damping[1] = -nominal_damping  # env 1: friction, no damping
    friction[1] = 0.08
    damping[2] += 0.05  # env 2: damping only
    friction[3], damping[3] = 0.05, 0.02  # env 3: both
    friction[4, 0], damping[4] = 0.1, -nominal_damping  # env 4: friction on one dof, no damping
    params = dataclasses.replace(params, joint_friction_delta=friction, joint_damping_delta=damping)
    for world in (None, params):
        sims = [
            (make_simulator("pinocchio", robot, n), _batched),
            (make_simulator("pinocchio", robot, n), reference_step),
        ]
        _drive(sims, robot, steps=16, seed=12, params=world)


def test_an_environment_does_not_depend_on_its_batch():
    """Bit-level determinism: the same run twice gives the same bits, and an environment stepped in
    a batch of 6 follows exactly the trajectory it follows alone (same parameters, commands, jitter)."""
    robot = robots.load("acrobot")
    world = PROFILES["severe"]
    rng = np.random.default_rng(2)
    n, steps = 6, 30
    commands = rng.uniform(-8.0, 8.0, (steps, n, 1)) * (rng.random((steps, n, 1)) < 0.7)
    substeps = rng.integers(8, 13, (steps, n))
    start = JointState(np.tile(robot.default_pose, (n, 1)) + rng.uniform(-0.1, 0.1, (n, 2)), np.zeros((n, 2)))
    params = resolve("high").sample_params(robot, n, rng)

    def run(ids):
        sim = make_simulator("proxy", robot, len(ids), world)
        sim.set_params(_take(params, ids))
        sim.reset(start.take(ids))
        out = []
        for t in range(steps):
            sim.step(commands[t, ids], substeps[t, ids])
            state = sim.state()
            out.append(np.concatenate([state.joint_pos, state.joint_vel], axis=1))
        return np.stack(out, axis=1)

    everyone = run(np.arange(n))
    assert np.array_equal(everyone, run(np.arange(n)))
    for k in (0, 3, 5):
        assert np.array_equal(run(np.array([k]))[0], everyone[k]), f"env {k} alone differs from env {k} in the batch"
    assert np.array_equal(run(np.array([4, 1]))[1], everyone[1])


def _take(params: ParamBatch, ids: np.ndarray) -> ParamBatch:
    return ParamBatch(**{f.name: getattr(params, f.name)[ids] for f in dataclasses.fields(params)})


def test_vector_space_integration_is_pin_integrate():
    """The step integrates revolute and prismatic joints as q + h v, which is pin.integrate there
    (and only there: continuous joints keep pin.integrate)."""
    panda = make_simulator("proxy", robots.load("panda"), 1)
    assert panda._vector_space
    assert not make_simulator("proxy", robots.load("cartpole"), 1)._vector_space
    model, rng = panda.model, np.random.default_rng(4)
    for _ in range(2000):
        q = rng.uniform(-3.0, 3.0, model.nq)
        dq = rng.normal(0.0, 1.0, model.nv) * 10.0 ** rng.integers(-8, 0, model.nv)
        assert np.array_equal(pin.integrate(model, q, dq), q + dq)
