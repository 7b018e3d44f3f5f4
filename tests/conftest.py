"""Shared fixtures: tiny robots built from inline URDF strings, the registered robots, and one tiny
trained cart-pole policy with its evaluations (shared by the evaluate, report and gate tests)."""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest

import robots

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


@pytest.fixture
def write_urdf(tmp_path: Path):
    def write(text: str, name: str = "robot.urdf") -> Path:
        path = tmp_path / name
        path.write_text(text)
        return path

    return write


@pytest.fixture
def tree_robot(write_urdf) -> robots.Robot:
    return robots.robot_from_urdf(write_urdf(tree_urdf()))


ROBOT_NAMES = robots.available()


@pytest.fixture(scope="session")
def policy_dir(tmp_path_factory):
    """A cart-pole policy after 2 tiny PPO iterations: real files, not a good policy."""
    from pipeline.stages.train import train
    from tests.test_train import tiny

    out = tmp_path_factory.mktemp("policy") / "cartpole"
    train(tiny(iterations=2), out, progress=False)
    return out


@pytest.fixture(scope="session")
def evaluated(policy_dir, tmp_path_factory):
    """(folder, summary) of a small evaluation of ``policy_dir`` with seed 0, robustness sweeps included."""
    from pipeline.stages.evaluate import evaluate

    out = tmp_path_factory.mktemp("eval") / "run"
    summary = evaluate(policy_dir, out, episodes=6, seed=0, sweep_episodes=2, progress=False, workers=2)
    return out, summary
