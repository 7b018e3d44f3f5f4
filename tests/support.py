"""Helpers shared by the tests (fixtures live in conftest.py): tiny robots built from inline URDF
strings, the registered robot names, the repository's paths and a tiny training config."""

from __future__ import annotations

import dataclasses
import sys
import textwrap
from pathlib import Path

import numpy as np
import pandas as pd

import robots
from pipeline.config import Config, load_config
from pipeline.sim.base import BaseState, JointState

REPO = Path(__file__).resolve().parent.parent
CONFIGS = REPO / "pipeline" / "configs"
ROBOT_NAMES = robots.available()
"""Every registered robot: registry-wide tests iterate this, never a hand-written list."""
FIXED_BASE_ROBOTS = tuple(n for n in ROBOT_NAMES if not robots.load(n).floating_base)
"""The registered robots bolted to the world: parity's and the fixed-base tasks' domain."""
LEGGED_ROBOTS = tuple(n for n in ROBOT_NAMES if robots.load(n).floating_base)
"""The registered floating-base robots with feet: the contact conformance suite's domain."""


def _example_robot_data() -> Path:
    for site in map(Path, sys.path):
        candidate = site / "cmeel.prefix" / "share" / "example-robot-data" / "robots"
        if candidate.is_dir():
            return candidate
    return Path("example-robot-data-is-not-installed")


ERD = _example_robot_data()
"""example-robot-data 6.0.0's robots, installed as a dependency (third-party URDFs a new user brings)."""

AIRBORNE_HEIGHT_M = 1.0
"""Where ``state_of`` puts a floating base: high enough that no foot reaches the ground within the
short rollouts of the registry-wide backend tests (a fall of 0.2 s is 0.2 m)."""


def state_of(robot: robots.Robot, joint_pos: np.ndarray, joint_vel: np.ndarray, rng=None) -> JointState:
    """A JointState for any registered robot: a floating base gets an airborne base (upright at rest,
    or, given ``rng``, slightly tilted and moving), so tests written for joints apply to every robot."""
    joint_pos, joint_vel = np.atleast_2d(joint_pos), np.atleast_2d(joint_vel)
    if not robot.floating_base:
        return JointState(joint_pos, joint_vel)
    n = joint_pos.shape[0]
    base = BaseState.at_rest(np.tile([0.0, 0.0, AIRBORNE_HEIGHT_M], (n, 1)))
    if rng is not None:
        quat = np.column_stack([np.ones(n), rng.uniform(-0.1, 0.1, size=(n, 3))])
        quat /= np.linalg.norm(quat, axis=1, keepdims=True)
        base = BaseState(
            base.pos_w + rng.uniform(-0.1, 0.1, size=(n, 3)),
            quat,
            rng.uniform(-0.3, 0.3, size=(n, 3)),
            rng.uniform(-0.5, 0.5, size=(n, 3)),
        )
    return JointState(joint_pos, joint_vel, base)


ROD = '<inertial><origin xyz="0 0 {z}"/><mass value="{m}"/><inertia ixx="{i}" iyy="{i}" izz="0.0004" ixy="0" ixz="0" iyz="0"/></inertial>'


def rod(mass: float = 1.0, z: float = 0.25, i: float = 0.02) -> str:
    return ROD.format(m=mass, z=z, i=i)


def tree_urdf() -> str:
    """A branched robot whose URDF joint order differs from both breadth- and depth-first order.

    base -> a (hinge_a) -> a2 (hinge_a2), base -> b (slide_b) -> b2 (hinge_b2); the joints are
    listed in the file as hinge_b2, hinge_a, slide_b, hinge_a2.
    """
    return textwrap.dedent(
        f"""\
        <robot name="tree">
          <link name="base"/>
          <link name="a">{rod(1.0)}</link>
          <link name="a2">{rod(0.5, 0.2, 0.01)}</link>
          <link name="b">{rod(2.0, 0.1, 0.03)}</link>
          <link name="b2">{rod(0.3, 0.3, 0.005)}</link>
          <joint name="hinge_b2" type="revolute"><parent link="b"/><child link="b2"/><origin xyz="0 0 0.2" rpy="0.3 0 0"/><axis xyz="1 0 0"/><limit lower="-2" upper="2" effort="10" velocity="10"/><dynamics damping="0.02"/></joint>
          <joint name="hinge_a" type="continuous"><parent link="base"/><child link="a"/><origin xyz="0 0.3 0"/><axis xyz="0 1 0"/><dynamics damping="0.01"/></joint>
          <joint name="slide_b" type="prismatic"><parent link="base"/><child link="b"/><origin xyz="0 -0.3 0" rpy="0 0.2 0"/><axis xyz="1 0 0"/><limit lower="-1" upper="1" effort="50" velocity="5"/></joint>
          <joint name="hinge_a2" type="revolute"><parent link="a"/><child link="a2"/><origin xyz="0 0 0.5" rpy="0 0 0.4"/><axis xyz="0 1 1"/><limit lower="-2.5" upper="2.5" effort="10" velocity="10"/></joint>
        </robot>
        """
    )


def tiny(name: str = "cartpole", **train_overrides) -> Config:
    """The shipped config of experiment ``name``, shrunk to seconds of training: exactly its
    iterations (no quick evaluations, so no stop at the threshold) unless ``train_overrides`` say."""
    config = load_config(CONFIGS / f"{name}.toml")
    train = {"eval_episodes": 8, "eval_interval": 0, "stop_at_threshold": False, **train_overrides}
    return dataclasses.replace(
        config,
        env=dataclasses.replace(config.env, num_envs=32),
        ppo=dataclasses.replace(config.ppo, num_steps_per_env=8),
        train=dataclasses.replace(config.train, **train),
    )


def cell_episodes(
    domain: str, scores, cell: str, level, seed: int, success_above: float = 0.5, **columns
) -> pd.DataFrame:
    """One sweep cell's episodes in one domain as the sweep's episode table holds them (the synthetic
    sweeps of the analysis tests): success is a score above ``success_above``; ``columns`` adds e.g.
    the memory variant."""
    return pd.DataFrame(
        {
            "domain": domain,
            "episode": np.arange(len(scores)),
            "normalised_score": scores,
            "success": scores > success_above,
            "parameter": "",
            "cell": cell,
            "level": level,
            **columns,
            "seed": seed,
        }
    )


def train_record(converged: bool | None) -> dict:
    """A sweep cell's train summary as cell.json holds it; ``converged`` None: trained without
    ``stop_at_threshold`` (no converged or iteration_budget keys)."""
    train = {
        "success_rate": 0.95,
        "mean_normalised_score": 0.8,
        "mean_return": 300.0,
        "zero_action_mean_return": 10.0,
        "diverged": 0,
        "episodes": 100,
        "iterations": 40,
        "train_wall_time_s": 20.0,
        "steps_per_s": 1000.0,
        "env_steps": 40000,
        "time_to_threshold_s": None,
        "success_threshold": 0.9,
    }
    return train if converged is None else {**train, "converged": converged, "iteration_budget": 80}
