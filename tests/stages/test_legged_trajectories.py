"""What an evaluation records step by step: for a legged robot also the base pose and each foot's
contacts, at the state each step reached (before an auto-reset); a fixed-base robot's trajectories keep
exactly their old columns."""

from __future__ import annotations

import numpy as np
import pytest

import robots
from pipeline.artifacts import TRAJECTORY_COLUMNS, action_column, joint_position_column
from pipeline.artifacts.evaluation import BASE_POSE_COLUMNS, foot_contact_column, foot_force_column
from pipeline.rollout import run_episodes, zero_action_policy
from pipeline.sim import make_simulator
from pipeline.stages.evaluate import NO_RANDOMIZATION, Domain, _trajectory_rows
from pipeline.tasks import make_task
from pipeline.tasks.locomotion import QuadrupedVelocity


class _Short(QuadrupedVelocity):
    episode_length_s = 0.2  # 10 control steps: every episode ends, and resets, inside the recording


class _Longer(QuadrupedVelocity):
    episode_length_s = 0.4  # the same first 10 steps (draws are keyed per episode), no reset among them


def _record(task, n: int = 2) -> dict:
    sim = make_simulator("mujoco", task.robot, n)
    try:
        return run_episodes(
            task, sim, NO_RANDOMIZATION, 0, zero_action_policy(task.contract().num_actions), record=True
        )
    finally:
        sim.close()


@pytest.fixture(scope="module")
def go1():
    robot = robots.load("go1")
    return robot, _record(_Short(robot)), _record(_Longer(robot))


def test_base_pose_and_foot_contacts_are_recorded_at_the_state_each_step_reached(go1):
    robot, short, longer = go1
    steps, n, feet = 10, 2, len(robot.feet)
    assert short["base_pos_w"].shape == (steps, n, 3) and short["base_quat_wxyz"].shape == (steps, n, 4)
    assert short["foot_force_n"].shape == short["foot_contact"].shape == (steps, n, feet)
    assert short["foot_contact"].dtype == bool
    np.testing.assert_array_equal(short["foot_contact"], short["foot_force_n"] > 0)
    np.testing.assert_allclose(np.linalg.norm(short["base_quat_wxyz"], axis=2), 1.0, atol=1e-9)
    assert short["foot_contact"][2:].any()  # the stand pose puts feet on the ground
    # Step 10 ends every episode of the short task and resets it: what it recorded is the state the
    # step reached, as in the longer task (same draws, no reset), not the next episode's start.
    for key in ("base_pos_w", "base_quat_wxyz", "foot_force_n", "foot_contact", "joint_pos"):
        np.testing.assert_array_equal(short[key], longer[key][:steps], err_msg=key)
    start_m = short["start"].base.pos_w
    assert np.all(np.abs(short["base_pos_w"][-1] - start_m).max(axis=1) > 1e-4)


def test_legged_trajectory_rows_hold_the_base_pose_and_each_foot(go1):
    robot, short, _ = go1
    task = _Short(robot)
    contract = task.contract()
    table = _trajectory_rows(Domain("mujoco", "mujoco", NO_RANDOMIZATION), short, contract, 2, robot.foot_names)
    expected = [
        *TRAJECTORY_COLUMNS,
        *(joint_position_column(j) for j in contract.joint_names),
        *(action_column(j) for j in contract.actuated),
        *BASE_POSE_COLUMNS,
        *(foot_force_column(f) for f in robot.foot_names),
        *(foot_contact_column(f) for f in robot.foot_names),
    ]
    assert list(table.columns) == expected
    assert len(table) == int(short["length"][:2].sum())
    for episode in (0, 1):
        rows = table[table["episode"] == episode]
        pose = rows[list(BASE_POSE_COLUMNS)].to_numpy()
        np.testing.assert_array_equal(pose[:, :3], short["base_pos_w"][: len(rows), episode])
        np.testing.assert_array_equal(pose[:, 3:], short["base_quat_wxyz"][: len(rows), episode])
        for i, foot in enumerate(robot.foot_names):
            assert rows[foot_contact_column(foot)].dtype == bool
            np.testing.assert_array_equal(rows[foot_force_column(foot)], short["foot_force_n"][: len(rows), episode, i])
            np.testing.assert_array_equal(
                rows[foot_contact_column(foot)], short["foot_contact"][: len(rows), episode, i]
            )


def test_fixed_base_trajectories_keep_exactly_the_old_columns():
    robot = robots.load("cartpole")
    task = make_task("cartpole_swingup", robot)
    results = _record(task, n=2)
    assert not {"base_pos_w", "base_quat_wxyz", "foot_force_n", "foot_contact"} & set(results)
    contract = task.contract()
    table = _trajectory_rows(Domain("mujoco", "mujoco", NO_RANDOMIZATION), results, contract, 2, robot.foot_names)
    assert list(table.columns) == [
        *TRAJECTORY_COLUMNS,
        *(joint_position_column(j) for j in contract.joint_names),
        *(action_column(j) for j in contract.actuated),
    ]
