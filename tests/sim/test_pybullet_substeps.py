"""PyBullet sub-steps a robot whose joint damping is stiff for its physics step (explicit damping
is unstable at h D / M >= 2), and only such a robot: the shipped ones keep single steps."""

from __future__ import annotations

import numpy as np
import pytest

import robots
from pipeline.config import ConfigError
from pipeline.sim import make_simulator, pybullet_backend
from pipeline.sim.parity import format_table, run_parity
from pipeline.sim.pybullet_backend import DAMPING_RULE, damping_substeps
from pipeline.sim.reference import RigidBodyReference
from tests.support import ERD, ROBOT_NAMES

XARM7 = ERD / "xarm_description" / "urdf" / "xarm7.urdf"
"""A third-party arm with D = 2 N·m·s/rad on a wrist of 0.14 g·m²: h D / M = 28.6 at 2 ms."""


@pytest.fixture(scope="module")
def xarm7():
    return robots.robot_from_urdf(XARM7)


@pytest.mark.parametrize(("urdf", "substeps"), [(XARM7, 30), (ERD / "z1_description" / "urdf" / "z1.urdf", 7)])
def test_stiffly_damped_arms_pass_parity_pybullet_vs_pinocchio(urdf, substeps):
    """Single-stepped, PyBullet's rollouts diverged (xArm7: 1.7e5 rad; the Unitree Z1's gripper,
    h D / M = 6.25, failed too). Two samples, both of which stick under the xArm's friction, also
    used to crash the acceleration row (an empty maximum)."""
    robot = robots.robot_from_urdf(urdf)
    rows = run_parity(robot, samples=2, backends=("pybullet", "pinocchio"))
    assert {r.check for r in rows} == {"accel", "rollout", "limit"}
    assert all(r.passed for r in rows), format_table(robot, rows)
    rollouts = [r for r in rows if r.check == "rollout"]
    assert len(rollouts) == 2 and all(r.error < 5e-3 for r in rollouts), format_table(robot, rollouts)
    assert all(f"{substeps} sub-steps" in r.note for r in rollouts)


def test_parity_without_samples_is_a_config_error(xarm7):
    with pytest.raises(ConfigError, match="at least 1 sample"):
        run_parity(xarm7, samples=0)


def test_the_xarm7_substep_count_satisfies_the_stability_rule(xarm7):
    k, ratio, joint = damping_substeps(xarm7)
    h = xarm7.timestep_s
    ref = RigidBodyReference(xarm7)
    inertia = ref.joint_inertia(np.array(xarm7.default_pose))
    per_joint = h * ref.joint_damping / np.diag(inertia)
    assert (joint, ratio) == ("joint7", pytest.approx(28.614, abs=1e-3))
    assert np.all(h / k * ref.joint_damping / np.diag(inertia) < DAMPING_RULE)
    # ... on the coupled joints too (the bound on every diagonal ratio), and k is the least that does it.
    rho = np.max(np.linalg.eigvals(np.linalg.solve(inertia, np.diag(ref.joint_damping))).real)
    assert h / k * rho < DAMPING_RULE <= h / (k - 1) * rho
    assert rho >= per_joint.max() / h
    sim = make_simulator("pybullet", xarm7, 1)
    try:
        assert sim.damping_substeps == k == 30
        assert sim.client.getPhysicsEngineParameters()["fixedTimeStep"] == pytest.approx(h / k)
    finally:
        sim.close()


def test_a_substepped_robot_is_noted_once_on_stderr(xarm7, monkeypatch, capsys):
    monkeypatch.setattr(pybullet_backend, "_NOTED", set())
    for _ in range(2):
        make_simulator("pybullet", xarm7, 1).close()
    err = capsys.readouterr().err
    assert err.count("note: ") == 1
    assert "PyBullet takes 30 sub-steps of 0.0667 ms per 2 ms physics step" in err
    assert "joint7: 28.6 at 2 ms" in err


@pytest.mark.parametrize("name", ROBOT_NAMES)
def test_shipped_robots_keep_one_pybullet_step_per_physics_step(name, monkeypatch, capsys):
    monkeypatch.setattr(pybullet_backend, "_NOTED", set())
    robot = robots.load(name)
    assert damping_substeps(robot)[0] == 1
    sim = make_simulator("pybullet", robot, 1)
    try:
        assert sim.damping_substeps == 1
        assert sim.client.getPhysicsEngineParameters()["fixedTimeStep"] == robot.timestep_s
    finally:
        sim.close()
    assert "sub-steps" not in capsys.readouterr().err
