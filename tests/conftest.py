"""Shared fixtures: a tiny robot from an inline URDF string, and one tiny trained cart-pole policy with
its evaluation (shared by the evaluate, report and gate tests). Helpers live in tests/support.py."""

from __future__ import annotations

from pathlib import Path

import pytest

import robots
from tests.support import tree_urdf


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


@pytest.fixture(scope="session")
def policy_dir(tmp_path_factory):
    """A cart-pole policy after 2 tiny PPO iterations: real files, not a good policy."""
    from pipeline.stages.train import train
    from tests.support import tiny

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
