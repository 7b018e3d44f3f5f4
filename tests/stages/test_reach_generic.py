"""The generic reach task: any fixed-base PD robot with a [reach] table; the Panda's instance
(panda_reach) is the same task under its old name; configs are checked against what a task needs."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import robots
from pipeline.config import ConfigError, load_config
from pipeline.policy_io import ObsTerm
from pipeline.sim import JointState
from pipeline.sim.kinematics import PointKinematics
from pipeline.tasks import TASKS, StepContext, make_task
from robots.model import build_robot
from robots.urdf import parse_urdf
from tests.robots.test_reach_table import ARM, PD, REACH
from tests.support import CONFIGS, FIXED_BASE_ROBOTS, LEGGED_ROBOTS

REACH_ROBOTS = tuple(n for n in FIXED_BASE_ROBOTS if robots.load(n).reach is not None)
NO_REACH_ROBOTS = tuple(n for n in FIXED_BASE_ROBOTS if robots.load(n).reach is None)


def test_the_registry_has_reach_robots():
    assert "panda" in REACH_ROBOTS


def _context(task, n: int, rng) -> StepContext:
    start, goal = task.sample_start(n, rng)
    return StepContext(start, goal, np.zeros((n, len(task.robot.actuated))))


@pytest.mark.parametrize("name", REACH_ROBOTS)
def test_reach_drives_every_robot_with_a_reach_table(name):
    robot = robots.load(name)
    task = make_task("reach", robot)
    spec, n = robot.reach, 64
    ctx = _context(task, n, np.random.default_rng(0))
    low, high = np.array(spec.workspace_low_m), np.array(spec.workspace_high_m)
    assert np.all((ctx.goal >= low) & (ctx.goal <= high))
    assert np.abs(ctx.state.joint_pos - np.array(robot.default_pose)).max() <= task.start_range_rad
    ee = PointKinematics(robot, spec.link, spec.point_m)(ctx.state.joint_pos)
    terms = task.terms(ctx)
    np.testing.assert_array_equal(terms["ee_pos"], ee)
    np.testing.assert_array_equal(terms["target_pos"], ctx.goal)
    # At the target the reward is its maximum (1) and the step is in success; 10 cm away it is not.
    at_goal = dataclasses.replace(ctx, goal=ee)
    np.testing.assert_allclose(task.reward(at_goal, np.zeros((n, len(robot.actuated)))), 1.0)
    assert task.in_success(at_goal).all()
    away = dataclasses.replace(ctx, goal=ee + np.array([0.1, 0.0, 0.0]))
    assert not task.in_success(away).any() and task.reward(away, None).max() < 0.5
    contract = task.contract()
    assert contract.task == "reach" and contract.robot == name and contract.joint_names == robot.joint_names
    sizes = {t.name: t.size for t in contract.observation}
    assert sizes == {"joint_pos_rel": robot.n_joints, "joint_vel": robot.n_joints, "ee_pos": 3, "target_pos": 3,
                     "last_action": len(robot.actuated)}  # fmt: skip


def test_panda_reach_is_the_generic_reach_under_its_old_name():
    """Same starts, goals, terms and rewards; only the task's and the end-effector term's names differ."""
    panda = robots.load("panda")
    old, new = make_task("panda_reach", panda), make_task("reach", panda)
    a, b = _context(old, 32, np.random.default_rng(5)), _context(new, 32, np.random.default_rng(5))
    np.testing.assert_array_equal(a.state.joint_pos, b.state.joint_pos)
    np.testing.assert_array_equal(a.goal, b.goal)
    ta, tb = old.terms(a), new.terms(b)
    np.testing.assert_array_equal(ta.pop("flange_pos"), tb.pop("ee_pos"))
    assert ta.keys() == tb.keys() and all(np.array_equal(ta[k], tb[k]) for k in ta)
    np.testing.assert_array_equal(old.reward(a, None), new.reward(b, None))
    ca, cb = old.contract(), new.contract()
    assert [t.name for t in ca.observation] == ["joint_pos_rel", "joint_vel", "flange_pos", "target_pos", "last_action"]
    renamed = tuple(
        ObsTerm("ee_pos", *dataclasses.astuple(t)[1:]) if t.name == "flange_pos" else t for t in ca.observation
    )
    assert dataclasses.replace(ca, task="reach", observation=renamed) == cb


def test_panda_reach_draws_goals_in_the_box_it_used_to_hard_code():
    """The workspace is robot.toml's now; the draw is the one the hard-coded box gave."""
    task = make_task("panda_reach", robots.load("panda"))
    _, goal = task.sample_start(16, np.random.default_rng(3))
    rng = np.random.default_rng(3)
    rng.uniform(-0.1, 0.1, (16, 7))
    np.testing.assert_array_equal(goal, rng.uniform(np.array([0.35, -0.25, 0.25]), np.array([0.6, 0.25, 0.6]), (16, 3)))


@pytest.mark.parametrize("name", NO_REACH_ROBOTS)
def test_a_robot_without_a_reach_table_is_refused_naming_it(name):
    with pytest.raises(robots.RobotError, match=r"needs a \[reach\] table in robot '" + name):
        make_task("reach", robots.load(name))


@pytest.mark.parametrize("name", LEGGED_ROBOTS)
def test_a_floating_base_robot_is_refused(name):
    with pytest.raises(robots.RobotError, match="needs a fixed-base robot"):
        make_task("reach", robots.load(name))


def test_a_torque_robot_is_refused():
    torque = build_robot(parse_urdf(ARM), {"reach": REACH}, "arm/robot.toml")
    with pytest.raises(robots.RobotError, match="commands PD position targets"):
        make_task("reach", torque)
    task = make_task("reach", build_robot(parse_urdf(ARM), {"reach": REACH, "actuator": PD}, "arm/robot.toml"))
    start = JointState(np.zeros((1, 2)), np.zeros((1, 2)))
    np.testing.assert_allclose(task.ee(start.joint_pos), [[0.0, 0.0, 1.0]])  # the tip, 1 m up


def test_robot_specific_tasks_still_refuse_other_robots():
    with pytest.raises(robots.RobotError, match="task 'panda_reach' is written for robot 'panda'"):
        make_task("panda_reach", robots.load("cartpole"))
    assert TASKS["reach"].robot_name == ""


def _config(tmp_path, experiment: str):
    path = tmp_path / "c.toml"
    path.write_text(f"[experiment]\nname = 'x'\n{experiment}\n")
    return path


@pytest.mark.parametrize(
    ("experiment", "message"),
    [
        (
            "task = 'reach'\nrobot = 'cartpole'",
            "experiment.robot: task 'reach' needs a [reach] table in robot 'cartpole'",
        ),
        ("task = 'reach'\nrobot = 'go1'", "experiment.robot: task 'reach' needs a fixed-base robot"),
        ("task = 'reach'\nrobot = 'ur5'", "unknown robot 'ur5' (choose from"),
        ("task = 'reach'\nrobot = 'ur5'\nrobot_dir = 'nowhere'", "experiment.robot_dir: "),
        (
            "task = 'panda_reach'\nrobot = 'acrobot'",
            "experiment.robot: task 'panda_reach' is written for robot 'panda'",
        ),
    ],
)
def test_a_config_is_checked_against_what_its_task_needs(tmp_path, experiment, message):
    with pytest.raises(ConfigError) as info:
        load_config(_config(tmp_path, experiment))
    assert message in str(info.value) and "\n" not in str(info.value)


def test_a_generic_task_config_loads_for_a_robot_that_has_what_it_needs(tmp_path):
    config = load_config(_config(tmp_path, "task = 'reach'\nrobot = 'panda'"))
    assert config.experiment.task == "reach" and config.experiment.robot_dir == ""
    assert "robot_dir" not in config.to_dict()["experiment"]  # recorded configs of registered robots: as before
    assert load_config(CONFIGS / "panda.toml").to_dict()["experiment"] == {
        "name": "panda",
        "task": "panda_reach",
        "robot": "panda",
        "seed": 1,
    }
