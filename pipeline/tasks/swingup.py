"""Swing-up tasks: the cart-pole (ending balanced) and the acrobot."""

from __future__ import annotations

import numpy as np

from pipeline.sim import JointState
from pipeline.sim.base import wrap_to_pi
from pipeline.tasks.base import StepContext, Task, term

SLIDER, HINGE = 0, 1


class CartpoleSwingup(Task):
    """Swing the pole up from hanging and balance it, cart kept on the rail.

    Reward (DeepMind Control Suite's swing-up shape, in [0, 1]): upright x centred x small control
    x small angular velocity. Failure: the cart leaves |x| < 2.8 m. Success: pole within 0.2 rad of
    upright and cart on the rail for the whole final second.
    """

    name = "cartpole_swingup"
    robot_name = "cartpole"
    episode_length_s = 5.0
    success_window_s = 1.0
    rail_limit_m = 2.8
    upright_tolerance_rad = 0.2

    def observation_terms(self):
        return (
            term("cart_pos", 0.5, 0.005),
            term("pole_cos_sin", (1.0, 1.0), 0.01),
            term("joint_vel", (0.2, 0.1), (0.02, 0.05)),
            term("last_action", 1.0, 0.0),
        )

    def action_scale_offset(self):
        return np.array(self.robot.torque_limit), np.zeros(1)

    def sample_start(self, n, rng):
        pos = np.empty((n, 2))
        pos[:, SLIDER] = rng.uniform(-0.2, 0.2, n)
        pos[:, HINGE] = np.pi + rng.uniform(-0.2, 0.2, n)
        return JointState(pos, rng.uniform(-0.05, 0.05, (n, 2))), np.zeros((n, 0))

    def terms(self, ctx: StepContext):
        q, v = ctx.state.joint_pos, ctx.state.joint_vel
        return {
            "cart_pos": q[:, SLIDER : SLIDER + 1],
            "pole_cos_sin": np.stack([np.cos(q[:, HINGE]), np.sin(q[:, HINGE])], axis=1),
            "joint_vel": v,
            "last_action": ctx.last_action,
        }

    def reward(self, ctx, action):
        q, v = ctx.state.joint_pos, ctx.state.joint_vel
        upright = (1.0 + np.cos(q[:, HINGE])) / 2.0
        centred = (1.0 + np.exp(-0.5 * q[:, SLIDER] ** 2)) / 2.0
        small_control = (4.0 + (1.0 - np.clip(action[:, 0], -1, 1) ** 2)) / 5.0
        small_velocity = (1.0 + 1.0 / (1.0 + 0.1 * v[:, HINGE] ** 2)) / 2.0
        return upright * centred * small_control * small_velocity

    def failed(self, ctx):
        return np.abs(ctx.state.joint_pos[:, SLIDER]) > self.rail_limit_m

    def in_success(self, ctx):
        q = ctx.state.joint_pos
        return (np.abs(wrap_to_pi(q[:, HINGE])) < self.upright_tolerance_rad) & (
            np.abs(q[:, SLIDER]) < self.rail_limit_m
        )


class AcrobotSwingup(Task):
    """Swing the acrobot's tip up from hanging, driving only the elbow.

    Success: the tip rises one link length above the shoulder at some step of the episode: the
    classic acrobot goal (Sutton & Barto; Gym's Acrobot-v1), here without ending the episode there.
    Reward, in [0, 1]: ``goal_weight`` while the tip is at the goal height, plus the rest times the
    squared tip height mapped to [0, 1] (``reward``'s comment says why not the height alone).
    """

    name = "acrobot_swingup"
    robot_name = "acrobot"
    episode_length_s = 8.0
    success_mode = "any"
    upper_arm_m = 1.0
    """Shoulder-to-elbow length (the elbow joint's origin in acrobot.urdf)."""
    forearm_m = 1.0
    """Elbow-to-tip length."""
    success_height_m = 1.0
    """One link length above the shoulder."""
    goal_weight = 0.75
    """The reward's share paid while the tip is at the goal height (issue 15's recipe)."""

    def observation_terms(self):
        return (
            term("angles_cos_sin", (1.0, 1.0, 1.0, 1.0), 0.01),
            term("joint_vel", (0.1, 0.05), (0.02, 0.05)),
            term("last_action", 1.0, 0.0),
        )

    def action_scale_offset(self):
        return np.array(self.robot.torque_limit), np.zeros(1)

    def sample_start(self, n, rng):
        pos = np.stack([np.pi + rng.uniform(-0.1, 0.1, n), rng.uniform(-0.1, 0.1, n)], axis=1)
        return JointState(pos, rng.uniform(-0.05, 0.05, (n, 2))), np.zeros((n, 0))

    def tip_height_m(self, joint_pos):
        """Tip height above the shoulder: links point along +z at q = 0 and turn about y."""
        q1, q2 = joint_pos[:, 0], joint_pos[:, 1]
        return self.upper_arm_m * np.cos(q1) + self.forearm_m * np.cos(q1 + q2)

    def terms(self, ctx):
        q = ctx.state.joint_pos
        return {
            "angles_cos_sin": np.concatenate([np.cos(q), np.sin(q)], axis=1),
            "joint_vel": ctx.state.joint_vel,
            "last_action": ctx.last_action,
        }

    def reward(self, ctx, action):
        # Why not the tip height alone (the reward until issue 15): folding the forearm up and
        # holding it there, tip level with the shoulder, earns half the maximum at every step, as
        # much as swinging through the goal height, so PPO settled there (0 % success on every
        # seed tried). Squaring the height pays the last metre more than the first, and the goal
        # term pays the time spent where success is counted: folded now earns 0.0625 a step, a
        # swing through the goal several times that.
        h = self.tip_height_m(ctx.state.joint_pos)
        reach = self.upper_arm_m + self.forearm_m
        height = (h + reach) / (2 * reach)
        at_goal = h >= self.success_height_m
        return self.goal_weight * at_goal + (1.0 - self.goal_weight) * height**2

    def in_success(self, ctx):
        return self.tip_height_m(ctx.state.joint_pos) >= self.success_height_m
