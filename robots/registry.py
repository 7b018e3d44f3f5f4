"""The shipped robots: one folder per robot under robots/, holding its URDF and robot.toml."""

from __future__ import annotations

import os
import shutil
from functools import cache
from pathlib import Path

from robots.model import Robot, load_robot_dir, robot_from_urdf
from robots.urdf import RobotError
from robots.urdf_copy import copy_urdf

ROBOTS_DIR = Path(__file__).resolve().parent


def available() -> tuple[str, ...]:
    return tuple(sorted(p.parent.name for p in ROBOTS_DIR.glob("*/robot.toml")))


def load(name: str, folder: str | Path | None = None) -> Robot:
    """The registered robot ``name`` (robots/<name>/), or, given ``folder``, the robot in that folder
    (a user's robot outside robots/: its robot.toml and the URDF it names), which must be called
    ``name`` (robot.toml's ``name``, else the URDF's robot name)."""
    if folder is None:
        return _registered(name)
    return _from_folder(name, str(Path(folder).resolve()))


@cache
def _registered(name: str) -> Robot:
    if name not in available():
        raise RobotError(f"unknown robot {name!r}; available: {', '.join(available())}")
    return load_robot_dir(ROBOTS_DIR / name)


@cache
def _from_folder(name: str, folder: str) -> Robot:
    if not (Path(folder) / "robot.toml").is_file():
        raise RobotError(f"{folder}: no robot.toml (write one with `python -m pipeline init-robot`)")
    robot = load_robot_dir(Path(folder))
    if robot.name != name:
        raise RobotError(f"{folder}/robot.toml: the robot is named {robot.name!r}, not {name!r}")
    return robot


POLICY_ROBOT = "robot"
"""The folder inside a policy folder that holds the robot it was trained for, when that robot is not
a registered one: robot.toml as written and the URDF it names, copied as robot.urdf (meshes are not
copied: they carry no physics, and the report draws links without them)."""


def save_policy_robot(folder: str | Path, robot: Robot, policy_dir: Path) -> None:
    """Copy the robot in ``folder`` (loaded as ``robot``) into ``policy_dir``/robot/, so the policy
    folder alone tells an evaluator which robot it drives."""
    dest = Path(policy_dir) / POLICY_ROBOT
    dest.mkdir()
    shutil.copyfile(Path(folder) / "robot.toml", dest / "robot.toml")
    copy_urdf(robot.urdf.path, dest / "robot.urdf")  # mesh names that would not load from there: dropped


def load_policy_robot(name: str, policy_dir: str | Path) -> Robot:
    """The robot a policy folder was trained for: its own copy (robot/) when it has one, else the
    registered robot ``name``."""
    dest = Path(policy_dir) / POLICY_ROBOT
    if not (dest / "robot.toml").is_file():
        return load(name)
    robot = load_robot_dir(dest, urdf=dest / "robot.urdf")
    if robot.name != name:
        raise RobotError(f"{dest}/robot.toml: the robot is named {robot.name!r}, the policy's contract {name!r}")
    return robot


def resolve(robot: str | None = None, urdf: str | Path | None = None, repair: bool = False) -> Robot:
    """The robot a command names by --robot NAME (a registered robot, or a robot folder when the value
    is a path: my_robots/ur5/) or --urdf PATH (exactly one); ``repair`` (--repair, with
    --urdf only) replaces the URDF's defective inertias instead of refusing them."""
    if (robot is None) == (urdf is None):
        raise RobotError("give exactly one of --robot NAME or --urdf PATH")
    if repair and robot is not None:
        raise RobotError("--repair goes with --urdf (a registered robot sets repair_inertia = true in robot.toml)")
    if robot is not None and ("/" in robot or os.sep in robot):  # a path: a robot folder outside robots/
        return load_robot_dir(Path(robot))
    return load(robot) if robot is not None else robot_from_urdf(urdf, repair=repair)
