"""A user's legged robot from its URDF alone: what ``conformance --urdf`` needs and nothing more.

The metadata a shipped legged robot keeps in robot.toml is filled in here with stated defaults: a
floating base, the feet (``--feet``, or every leaf link with a sphere collision), PD actuators on
every movable joint at one kp and kd, the stand pose from an SRDF's ``standing`` group state when
one is given (else the URDF's zero pose kept off the limits), and the Go1's 4 ms / 50 Hz timing.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

from robots.model import Robot, build_robot
from robots.urdf import RobotError, load_urdf

DEFAULT_KP = 30.0
"""N·m/rad: the Go1's; a stance is held by the gravity feedforward, not by stiffness."""
DEFAULT_KD = 1.0
STAND_STATE = "standing"


def srdf_pose(path: Path, joints: tuple[str, ...], state: str = STAND_STATE) -> dict[str, float]:
    """The joint values of an SRDF group state (by default 'standing'), for the robot's joints."""
    try:
        root = ET.parse(path).getroot()
    except FileNotFoundError:
        raise RobotError(f"{path}: no such SRDF file") from None
    except ET.ParseError as exc:
        raise RobotError(f"{path}: not valid XML ({exc})") from None
    for group in root.findall("group_state"):
        if group.get("name") == state:
            pose = {}
            for joint in group.findall("joint"):
                if joint.get("name") in joints:
                    try:
                        pose[joint.get("name")] = float(joint.get("value", ""))
                    except ValueError:
                        raise RobotError(
                            f"{path}: joint '{joint.get('name')}' of '{state}' is not one number"
                        ) from None
            return pose
    raise RobotError(f"{path}: no group_state named '{state}'")


def legged_from_urdf(
    path: str | Path,
    feet: list[str] | None = None,
    srdf: str | Path | None = None,
    kp: float = DEFAULT_KP,
    kd: float = DEFAULT_KD,
    repair: bool = False,
) -> Robot:
    """A floating-base, PD-actuated robot from a URDF; see the module docstring for the defaults.
    ``repair``: replace defective inertias instead of refusing them (robots.repair)."""
    urdf = load_urdf(path, repair)
    joints = tuple(j.name for j in urdf.movable_joints)
    meta: dict = {
        "base": {"floating": True},
        "timestep_s": 0.004,
        "decimation": 5,
        "actuator": {"kind": "pd", "kp": dict.fromkeys(joints, kp), "kd": dict.fromkeys(joints, kd)},
    }
    if feet:
        meta["feet"] = {"links": list(feet)}
    if srdf is not None:
        meta["default_pose"] = srdf_pose(Path(srdf), joints)
    return build_robot(urdf, meta, str(path))
