"""Reach: bring an arm's end effector to a random target in its workspace with PD joint targets.

Generic over robot descriptions: ``Reach`` (task ``reach``) drives any fixed-base, PD-actuated robot
whose robot.toml has a ``[reach]`` table (the end-effector link, an optional point on it, and the
target box; see ``robots.model.ReachSpec``). ``PandaReach`` (task ``panda_reach``) is the Panda's
instance, kept under its own name so the shipped configs, baselines and policies stay valid: the same
observation terms (the end-effector term is called ``flange_pos`` there) and the same numbers.
"""

from __future__ import annotations

import numpy as np

from pipeline.sim import JointState
from pipeline.sim.kinematics import PointKinematics
from pipeline.tasks.base import Task, term
from robots import Robot, RobotError


class Reach(Task):
    """Reward in [0, 1]: 0.7 (1 - tanh(d / 0.1 m)) + 0.3 exp(-(d / 0.02 m)²), d the end-effector-to-
    target distance. Success: within 2 cm of the target for the final 0.2 s. Episodes start within
    0.1 rad of the default pose; targets are drawn uniformly in ``[reach]``'s workspace box."""

    name = "reach"
    episode_length_s = 3.0
    success_window_s = 0.2
    goal_size = 3
    encoder_term = "joint_pos_rel"
    """The end-effector position is forward kinematics of the measured (noisy, biased, quantised)
    joint positions: sensor errors reach the task-relevant signal, as on a real arm."""
    ee_term = "ee_pos"
    """Name of the end-effector position observation term."""
    success_distance_m = 0.02
    action_range_rad = 1.0
    """PD targets span +-1 rad around the default pose."""
    start_range_rad = 0.1
    """Initial joint positions: the default pose plus a uniform draw in +-this."""

    def __init__(self, robot: Robot):
        super().__init__(robot)
        spec = robot.reach
        self.ee = PointKinematics(robot, spec.link, spec.point_m)
        self.workspace_m = (np.array(spec.workspace_low_m), np.array(spec.workspace_high_m))
        """Target box (world frame, metres): (low corner, high corner)."""

    @classmethod
    def check_robot(cls, robot: Robot) -> None:
        super().check_robot(robot)
        if robot.floating_base:
            raise RobotError(f"task '{cls.name}' needs a fixed-base robot; '{robot.name}' has a floating base")
        if robot.reach is None:
            raise RobotError(
                f"task '{cls.name}' needs a [reach] table in robot '{robot.name}''s robot.toml "
                "(link, workspace_low_m, workspace_high_m; `python -m pipeline init-robot` writes a guess)"
            )
        if robot.actuator_kind != "pd":
            raise RobotError(
                f"task '{cls.name}' commands PD position targets; robot '{robot.name}' has "
                f'{robot.actuator_kind} actuators (set [actuator] kind = "pd" with kp and kd)'
            )

    def observation_terms(self):
        n, a = self.robot.n_joints, len(self.robot.actuated)
        return (
            term("joint_pos_rel", np.ones(n), 0.002),
            term("joint_vel", np.full(n, 0.1), 0.02),
            term(self.ee_term, np.ones(3), 0.0),
            term("target_pos", np.ones(3), 0.0),
            term("last_action", np.ones(a), 0.0),
        )

    def action_scale_offset(self):
        n = len(self.robot.actuated)
        return np.full(n, self.action_range_rad), np.array(self.robot.default_pose)[self.robot.actuated_index]

    def sample_start(self, n, rng):
        r = self.start_range_rad
        pos = np.array(self.robot.default_pose) + rng.uniform(-r, r, (n, self.robot.n_joints))
        goal = rng.uniform(self.workspace_m[0], self.workspace_m[1], (n, 3))
        return JointState(pos, np.zeros_like(pos)), goal

    def distance_m(self, ctx):
        return np.linalg.norm(self.ee(ctx.state.joint_pos) - ctx.goal, axis=1)

    def terms(self, ctx):
        return {
            "joint_pos_rel": ctx.state.joint_pos - np.array(self.robot.default_pose),
            "joint_vel": ctx.state.joint_vel,
            self.ee_term: self.ee(ctx.state.joint_pos),
            "target_pos": ctx.goal,
            "last_action": ctx.last_action,
        }

    def reward(self, ctx, action):
        d = self.distance_m(ctx)
        return 0.7 * (1.0 - np.tanh(d / 0.1)) + 0.3 * np.exp(-((d / 0.02) ** 2))

    def in_success(self, ctx):
        return self.distance_m(ctx) < self.success_distance_m


class PandaReach(Reach):
    """The Panda's reach (flange ``panda_link8``, workspace from robots/panda/robot.toml's [reach]),
    under the name the shipped configs and policies use; bit-identical to the task before [reach]."""

    name = "panda_reach"
    robot_name = "panda"
    ee_term = "flange_pos"

    @property
    def flange(self) -> PointKinematics:
        return self.ee
