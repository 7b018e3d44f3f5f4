"""Parity: the three backends agree at nominal and perturbed parameters, and the check fails on
the interface bugs it exists to catch."""

from __future__ import annotations

import json
import subprocess
import sys
from importlib.metadata import distribution

import numpy as np
import pytest

import robots
from pipeline.sim import mujoco_backend
from pipeline.sim.parity import format_table, run_parity
from tests.support import FIXED_BASE_ROBOTS, ROBOT_NAMES


def _failures(rows):
    return [f"{r.condition} {r.check} {r.pair}: {r.error:.3g} > {r.tolerance:g} {r.note}" for r in rows if not r.passed]


# Legged robots prove their interface with the contact conformance suite (tests/sim/test_conformance.py).
@pytest.mark.parametrize("name", FIXED_BASE_ROBOTS)
def test_parity_passes_for_every_registered_robot(name):
    robot = robots.load(name)
    rows = run_parity(robot, samples=16)
    lower, upper = robot.position_limits()
    limited = np.isfinite(lower[robot.actuated_index]).any() or np.isfinite(upper[robot.actuated_index]).any()
    # 3 pairs x 2 conditions x (accel, rollout), and the limit rollout where an actuated joint has a limit.
    assert len(rows) == 12 + 6 * limited
    assert len([r for r in rows if r.check == "limit"]) == 6 * limited
    assert not _failures(rows), format_table(robot, rows)
    exact = [r for r in rows if set(r.pair) == {"mujoco", "pinocchio"} and r.check == "accel"]
    assert all(r.error <= 1e-6 for r in exact)  # "accelerations agree to 1e-6"


def test_parity_passes_for_a_branched_robot_with_odd_joint_order(tree_robot):
    rows = run_parity(tree_robot, samples=16)
    assert not _failures(rows), format_table(tree_robot, rows)


def _example_robot_data(suffix: str):
    dist = distribution("example-robot-data")
    matches = [f for f in dist.files if str(f).endswith(suffix)]
    assert matches, f"example-robot-data has no {suffix}"
    return dist.locate_file(matches[0])


@pytest.mark.parametrize(
    "urdf",
    [
        "ur_description/urdf/ur5_robot.urdf",
        "double_pendulum_description/urdf/double_pendulum.urdf",
        "so_arm_description/urdf/so101.urdf",
    ],
)
def test_parity_passes_for_third_party_urdfs_with_package_meshes(urdf):
    """Real URDFs this project did not write: package:// meshes, off-diagonal inertias, limits
    written as lower = upper = 0, joint damping on 0.3 kg links, joints listed tip-first, and a
    massless frame written with a token 1e-9 kg."""
    path = _example_robot_data(urdf)
    assert "package://" in path.read_text()
    robot = robots.robot_from_urdf(path)
    assert robot.urdf.meshes  # resolved for rendering, dropped from physics
    rows = run_parity(robot, samples=16)
    assert not _failures(rows), format_table(robot, rows)


def test_parity_fails_on_pybullets_default_inertia_import(monkeypatch):
    """Without URDF_USE_INERTIA_FROM_FILE, PyBullet recomputes inertia from collision shapes."""
    import pybullet

    monkeypatch.setattr(pybullet, "URDF_USE_INERTIA_FROM_FILE", 0)
    robot = robots.load("panda")
    rows = [r for r in run_parity(robot, samples=8) if "pybullet" in r.pair and r.check == "accel"]
    assert all(not r.passed and r.error > 1e-2 for r in rows)


def test_parity_fails_on_a_joint_order_bug(monkeypatch):
    """A backend that reads its joints in engine order instead of by name is caught."""
    original = mujoco_backend.MujocoSimulator.__init__

    def swapped(self, robot, num_envs, nthread=0):
        original(self, robot, num_envs, nthread)
        self._qpos_adr = self._qpos_adr[::-1].copy()
        self._dof_adr = self._dof_adr[::-1].copy()

    monkeypatch.setattr(mujoco_backend.MujocoSimulator, "__init__", swapped)
    rows = run_parity(robots.load("acrobot"), samples=8)
    mujoco_rows = [r for r in rows if "mujoco" in r.pair]
    assert mujoco_rows and all(not r.passed for r in mujoco_rows)
    assert all(r.passed for r in rows if "mujoco" not in r.pair)


def test_parity_cli_writes_json_and_exits_zero(tmp_path):
    out = tmp_path / "parity.json"
    result = subprocess.run(
        [sys.executable, "-m", "pipeline", "parity", "--robot", "cartpole", "--samples", "8", "--json", str(out)],
        capture_output=True,
        text=True,
    )
    assert result.returncode == 0, result.stderr
    assert "parity passed: 18 checks" in result.stdout  # the slider has limits: 6 limit rows
    data = json.loads(out.read_text())
    assert data["robot"] == "cartpole" and len(data["rows"]) == 18
    assert max(r["error"] for r in data["rows"] if r["check"] != "limit") < 1e-2
    assert all(r["passed"] and r["error"] <= r["tolerance"] for r in data["rows"])


def test_cli_help_and_robots_listing():
    help_text = subprocess.run([sys.executable, "-m", "pipeline", "--help"], capture_output=True, text=True).stdout
    assert "robots" in help_text and "parity" in help_text
    listing = subprocess.run([sys.executable, "-m", "pipeline", "robots"], capture_output=True, text=True).stdout
    for name in ROBOT_NAMES:
        assert name in listing
    assert "panda_joint7" in listing


def test_parity_is_deterministic_for_a_seed():
    robot = robots.load("cartpole")
    a = [r.error for r in run_parity(robot, samples=8, seed=3)]
    b = [r.error for r in run_parity(robot, samples=8, seed=3)]
    assert a == b
    assert np.all(np.isfinite(a))
