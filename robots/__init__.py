"""Robot descriptions: a registry of shipped robots (URDF + metadata) and loading of user URDFs."""

from robots.model import Robot, robot_from_urdf
from robots.registry import available, load, resolve
from robots.urdf import RobotError

__all__ = ["Robot", "RobotError", "available", "load", "resolve", "robot_from_urdf"]
