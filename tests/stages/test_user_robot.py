"""A robot the project does not ship, end to end through the command line: init-robot on
example-robot-data's UR5, train the generic reach task on it from a robot folder outside robots/,
then evaluate from the policy folder alone (the robot folder deleted first)."""

from __future__ import annotations

import json
import shutil

import pandas as pd

from pipeline import cli
from pipeline.policy_io import PolicyContract
from tests.robots.test_init_robot import UR5, UR5_JOINTS

CONFIG = """\
[experiment]
name = "ur5-tiny"
task = "reach"
robot = "ur5"
robot_dir = "robots/ur5"  # relative to this file

[env]
num_envs = 16

[ppo]
num_steps_per_env = 8

[train]
iterations = 2
eval_episodes = 4
eval_interval = 0
"""


def test_init_robot_train_and_evaluate_a_ur5_the_project_does_not_ship(tmp_path, capsys):
    robot_dir = tmp_path / "robots" / "ur5"
    assert cli.main(["init-robot", "--urdf", str(UR5), "--out", str(robot_dir)]) == 0
    (tmp_path / "ur5.toml").write_text(CONFIG)
    policy, evaluation = tmp_path / "runs" / "policy", tmp_path / "runs" / "eval"
    assert cli.main(["train", "--config", str(tmp_path / "ur5.toml"), "--out", str(policy)]) == 0
    contract = PolicyContract.load(policy / "policy.json")
    assert contract.robot == "ur5" and contract.task == "reach" and contract.joint_names == UR5_JOINTS
    assert (policy / "robot" / "robot.toml").read_text() == (robot_dir / "robot.toml").read_text()
    recorded = json.loads((policy / "config.json").read_text())["experiment"]
    assert recorded["robot_dir"] == str(robot_dir.resolve())

    shutil.rmtree(robot_dir)  # the policy folder alone must tell evaluate which robot it drives
    argv = ["evaluate", "--policy", str(policy), "--out", str(evaluation), "--episodes", "2", "--no-sweeps"]
    assert cli.main([*argv, "--workers", "1"]) == 0, capsys.readouterr().err
    episodes = pd.read_parquet(evaluation / "episodes.parquet")
    assert set(episodes["domain"]) >= {"mujoco", "pybullet", "proxy-nominal"}
    assert (episodes.groupby("domain").size() == 2).all()
    summary = json.loads((evaluation / "summary.json").read_text())
    assert summary["robot"] == "ur5" and summary["parity_passed"]
    assert (evaluation / "robot.urdf").is_file()
    assert cli.main(["report", "--in", str(evaluation), "--out", str(tmp_path / "report"), "--no-recording"]) == 0
    assert (tmp_path / "report" / "index.html").is_file()
