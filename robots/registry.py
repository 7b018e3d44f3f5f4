"""The shipped robots: one folder per robot under robots/, holding its URDF and robot.toml."""

from __future__ import annotations

from functools import cache
from pathlib import Path

from robots.model import Robot, load_robot_dir, robot_from_urdf
from robots.urdf import RobotError

ROBOTS_DIR = Path(__file__).resolve().parent


def available() -> tuple[str, ...]:
    return tuple(sorted(p.parent.name for p in ROBOTS_DIR.glob("*/robot.toml")))


@cache
def load(name: str) -> Robot:
    if name not in available():
        raise RobotError(f"unknown robot {name!r}; available: {', '.join(available())}")
    return load_robot_dir(ROBOTS_DIR / name)


def resolve(robot: str | None = None, urdf: str | Path | None = None) -> Robot:
    """The robot a command names by --robot NAME or --urdf PATH (exactly one)."""
    if (robot is None) == (urdf is None):
        raise RobotError("give exactly one of --robot NAME or --urdf PATH")
    return load(robot) if robot is not None else robot_from_urdf(urdf)
