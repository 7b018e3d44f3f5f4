"""The inertial regressor and the torque score of calibrate (pipeline.calibration.identifiability)."""

import numpy as np
import pinocchio as pin
import pytest

import robots
from pipeline.calibration import identifiability
from pipeline.calibration.logs import Run
from pipeline.sim import JointState, make_simulator
from randomization import ParamBatch
from randomization.profiles import make_profile

FIXED_BASE = [name for name in robots.available() if not robots.load(name).floating_base]


def _random_runs(robot, rng, rows=120) -> list[Run]:
    """Two runs of smooth random motion inside the joint limits (a sum of sines per joint)."""
    lo = np.array([j.lower for j in robot.joints])
    hi = np.array([j.upper for j in robot.joints])
    lo, hi = np.where(np.isfinite(lo), lo, -1.0), np.where(np.isfinite(hi), hi, 1.0)
    time_s = np.arange(rows) * robot.control_dt_s
    runs = []
    for k in range(2):
        freq, phase = rng.uniform(0.3, 2.0, (3, robot.n_joints)), rng.uniform(0, 2 * np.pi, (3, robot.n_joints))
        wave = np.sin(2 * np.pi * freq[None] * time_s[:, None, None] + phase[None]).mean(axis=1)
        q = (lo + hi) / 2 + 0.4 * (hi - lo) / 2 * wave
        qd = np.gradient(q, time_s, axis=0)
        runs.append(Run(f"run{k}", time_s, np.zeros((rows, len(robot.actuated))), q, qd))
    return runs


@pytest.mark.parametrize("name", FIXED_BASE)
def test_the_regressor_times_the_parameters_is_the_rigid_body_torque(name):
    """Y theta = RNEA (which includes the armature) at every sample, to 1e-9 of the torque's size."""
    robot = robots.load(name)
    q, qd, qdd = identifiability.samples(_random_runs(robot, np.random.default_rng(0)))
    regressor = identifiability.InertialRegressor(robot, q, qd, qdd)
    params = ParamBatch.nominal(robot, 1)
    params.link_mass_scale[:] *= 1.3  # not the URDF's own numbers
    params.joint_armature_delta[:] += 0.01
    model = identifiability.model_at(robot, params)
    data = model.createData()
    lay = regressor.layout
    # pin.rnea includes the armature's torque (armature x qdd) itself.
    expected = np.array([lay.rnea(model, data, a, b, c) for a, b, c in zip(q, qd, qdd, strict=True)])
    got = regressor.torques(regressor.theta(model))
    np.testing.assert_allclose(got, expected, atol=1e-9 * np.abs(expected).max())


def test_no_single_mass_of_the_panda_is_identifiable_and_the_first_two_not_at_all():
    """A serial revolute arm: link 1 turns about a vertical axis through its own frame and link 2's
    frame sits on that axis, so no torque depends on either mass; the others only act with their
    neighbours' first moments and inertias (share well below 1)."""
    robot = robots.load("panda")
    regressor = identifiability.InertialRegressor(
        robot, *identifiability.samples(_random_runs(robot, np.random.default_rng(1), rows=300))
    )
    shares = regressor.mass_shares()
    assert shares["panda_joint1"] < 1e-6 and shares["panda_joint2"] < 1e-6
    assert all(0.05 < shares[f"panda_joint{k}"] < 0.5 for k in range(3, 8)), shares
    assert regressor.identifiable_space().shape[0] < regressor.matrix.shape[2]


@pytest.mark.parametrize("name", FIXED_BASE)
def test_the_truth_model_is_the_proxy_s_own_payload_included(name):
    """model_at(profile's physics, profile's proxy terms) accelerates like the reality proxy does:
    the score's truth is the world record drew. Severe's inertial terms and payload; no friction or
    damping (forward_dynamics adds the passive forces, which are not inertial)."""
    robot = robots.load(name)
    profile = make_profile(
        "inertial",
        mass_error=0.2,
        inertia_error=0.2,
        com_offset_m=0.01,
        armature_error=0.005,
        payload_mass_fraction=0.25,
    )
    proxy = make_simulator("proxy", robot, 1, profile=profile)
    truth = identifiability.model_at(robot, profile.physics.compose(ParamBatch.nominal(robot, 1)), profile.proxy)
    q = np.array(robot.default_pose)[None] + 0.1
    tau = np.full((1, robot.n_joints), 3.0)
    expected = proxy.forward_dynamics(JointState(q, np.zeros_like(q)), tau)[0]
    lay = identifiability.InertialRegressor(robot, q, q * 0, q * 0).layout
    acc = pin.aba(truth, truth.createData(), lay.to_pin_q(q[0]), np.zeros(truth.nv), lay.to_pin_v(tau[0]))
    np.testing.assert_allclose(acc[lay.v_idx], expected, rtol=1e-9, atol=1e-9)


def test_the_torque_score_is_zero_for_the_truth_and_grows_with_the_mass_error():
    robot = robots.load("panda")
    regressor = identifiability.InertialRegressor(
        robot, *identifiability.samples(_random_runs(robot, np.random.default_rng(2)))
    )
    truth = identifiability.model_at(robot, ParamBatch.nominal(robot, 1))
    assert identifiability.torque_error(regressor, truth, truth)["overall"] == 0.0
    errors = []
    for scale in (1.05, 1.2):
        params = ParamBatch.nominal(robot, 1)
        params.link_mass_scale[:] = scale  # masses and inertias together: every torque x scale but armature's
        errors.append(
            identifiability.torque_error(regressor, identifiability.model_at(robot, params), truth)["overall"]
        )
    assert 0.0 < errors[0] < errors[1] <= 0.2 + 1e-9
