"""The contact conformance suite on every registered legged robot, and that it catches a broken backend."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

import robots
from pipeline.sim import conformance
from pipeline.sim.conformance import ConformanceRow, format_table, run_conformance
from tests.support import ERD, LEGGED_ROBOTS


@pytest.fixture(scope="module", params=LEGGED_ROBOTS)
def rows(request):
    robot = robots.load(request.param)
    return robot, run_conformance(robot, samples=8)


def test_every_check_passes_or_states_its_physical_cause(rows):
    robot, table = rows
    print(format_table(robot, table))
    failed = [r for r in table if r.status == "FAIL"]
    assert not failed, format_table(robot, failed)
    checks = {r.check for r in table}
    for expected in ("free-fall accel", "standing load", "standing drift", "standing height", "drop height"):
        assert expected in checks
    assert any(c.startswith("friction") for c in checks) and any(c.startswith("joint limit") for c in checks)
    engines = {r.engine for r in table if not r.cross_engine and r.check == "standing load"}
    assert engines == {"mujoco", "pybullet", "pinocchio"}


def test_a_disagreement_needs_a_stated_cause_and_force_balance_never_has_one():
    own = ConformanceRow("standing load", "mujoco", 0.5, 0.01, "relative", "why")
    assert own.status == "FAIL"
    excused = {check for check, _ in conformance.ENGINE_CAUSES}
    assert excused.isdisjoint({"standing load", "standing drift"}) and not any("limit" in c for c in excused)
    assert not any(key in conformance.CAUSES for key in ("standing load", "standing drift"))
    cross = ConformanceRow("drop height", "a vs b", 0.02, 0.01, "m", "why", cross_engine=True, cause="soft contact")
    assert cross.status == "disagree"
    unexplained = ConformanceRow("drop height", "a vs b", 0.02, 0.01, "m", "why", cross_engine=True)
    assert unexplained.status == "FAIL"
    assert ConformanceRow("x", "a", float("nan"), 1.0, "m", "why").status == "FAIL"


def test_a_backend_that_misreports_its_contact_forces_fails(monkeypatch):
    """Half the normal force from one engine: its standing-load row fails, the others pass."""
    from pipeline.sim.pybullet_backend import PybulletSimulator

    honest = PybulletSimulator.foot_contacts

    def halved(self):
        contacts = honest(self)
        return type(contacts)(contacts.normal_force_n / 2, contacts.in_contact)

    monkeypatch.setattr(PybulletSimulator, "foot_contacts", halved)
    table, _ = conformance.standing_rows(robots.load("go1"), ("mujoco", "pybullet"))
    load = {r.engine: r for r in table if r.check == "standing load"}
    assert load["pybullet"].status == "FAIL" and load["pybullet"].measured == pytest.approx(0.5, abs=0.02)
    assert load["mujoco"].status == "pass"


def test_the_command_writes_json_and_exits_0(tmp_path):
    out = tmp_path / "go1.json"
    result = subprocess.run(
        [sys.executable, "-m", "pipeline", "conformance", "--robot", "go1", "--samples", "4", "--json", str(out)],
        capture_output=True,
        text=True,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    data = json.loads(out.read_text())
    assert data["robot"] == "go1" and all(np.isfinite(r["measured"]) for r in data["rows"])
    assert {r["status"] for r in data["rows"]} <= {"pass", "disagree"}
    assert all(r["cause"] for r in data["rows"] if r["status"] == "disagree")


def test_a_fixed_base_robot_is_sent_to_parity():
    with pytest.raises(robots.RobotError, match="parity"):
        run_conformance(robots.load("panda"))


@pytest.mark.skipif(not (ERD / "a1_description").is_dir(), reason="example-robot-data is not installed")
@pytest.mark.parametrize("srdf", [True, False])
def test_another_quadruped_passes_as_a_new_user_would_run_it(srdf):
    """The Unitree A1 from example-robot-data, with nothing written for it: its URDF (feet found by
    their spheres), and its SRDF's stand pose or none (the zero pose kept off the limits)."""
    command = [sys.executable, "-m", "pipeline", "conformance", "--urdf", str(ERD / "a1_description/urdf/a1.urdf")]
    if srdf:
        command += ["--srdf", str(ERD / "a1_description/srdf/a1.srdf")]
    result = subprocess.run(command, capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "conformance passed" in result.stdout and "FAIL" not in result.stdout
