"""Panda reach: bring the flange to a random target in the workspace with PD joint targets."""

from __future__ import annotations

import numpy as np

from pipeline.sim import JointState
from pipeline.sim.kinematics import PointKinematics
from pipeline.tasks.base import Task, term

WORKSPACE_M = (np.array([0.35, -0.25, 0.25]), np.array([0.6, 0.25, 0.6]))
"""Target box (world frame, metres) in front of the robot."""


class PandaReach(Task):
    """Reward in [0, 1]: 0.7 (1 - tanh(d / 0.1 m)) + 0.3 exp(-(d / 0.02 m)²), d the flange-to-target
    distance. Success: within 2 cm of the target for the final 0.2 s."""

    name = "panda_reach"
    robot_name = "panda"
    episode_length_s = 3.0
    success_window_s = 0.2
    goal_size = 3
    encoder_term = "joint_pos_rel"
    """The flange position is forward kinematics of the measured (noisy, biased, quantised) joint
    positions: sensor errors reach the task-relevant signal, as on a real arm."""
    success_distance_m = 0.02
    action_range_rad = 1.0
    """PD targets span +-1 rad around the default pose."""

    def __init__(self, robot):
        super().__init__(robot)
        self.flange = PointKinematics(robot, "panda_link8")

    def observation_terms(self):
        n = self.robot.n_joints
        return (
            term("joint_pos_rel", np.ones(n), 0.002),
            term("joint_vel", np.full(n, 0.1), 0.02),
            term("flange_pos", np.ones(3), 0.0),
            term("target_pos", np.ones(3), 0.0),
            term("last_action", np.ones(n), 0.0),
        )

    def action_scale_offset(self):
        n = len(self.robot.actuated)
        return np.full(n, self.action_range_rad), np.array(self.robot.default_pose)[self.robot.actuated_index]

    def sample_start(self, n, rng):
        pos = np.array(self.robot.default_pose) + rng.uniform(-0.1, 0.1, (n, self.robot.n_joints))
        goal = rng.uniform(WORKSPACE_M[0], WORKSPACE_M[1], (n, 3))
        return JointState(pos, np.zeros_like(pos)), goal

    def distance_m(self, ctx):
        return np.linalg.norm(self.flange(ctx.state.joint_pos) - ctx.goal, axis=1)

    def terms(self, ctx):
        return {
            "joint_pos_rel": ctx.state.joint_pos - np.array(self.robot.default_pose),
            "joint_vel": ctx.state.joint_vel,
            "flange_pos": self.flange(ctx.state.joint_pos),
            "target_pos": ctx.goal,
            "last_action": ctx.last_action,
        }

    def reward(self, ctx, action):
        d = self.distance_m(ctx)
        return 0.7 * (1.0 - np.tanh(d / 0.1)) + 0.3 * np.exp(-((d / 0.02) ** 2))

    def in_success(self, ctx):
        return self.distance_m(ctx) < self.success_distance_m
