"""robot.toml's [reach] table (the generic reach task's end effector and workspace), read strictly."""

from __future__ import annotations

import pytest

import robots
from robots.model import build_robot
from robots.registry import ROBOTS_DIR
from robots.tomlfile import read_toml
from robots.urdf import load_urdf, parse_urdf
from tests.support import rod

ARM = f"""<robot name="arm">
  <link name="base"/>
  <link name="upper">{rod()}</link>
  <link name="fore">{rod()}</link>
  <link name="tip"/>
  <link name="plate"/>
  <joint name="shoulder" type="revolute"><parent link="base"/><child link="upper"/>
    <axis xyz="0 1 0"/><limit lower="-2" upper="2" effort="50" velocity="5"/></joint>
  <joint name="elbow" type="revolute"><parent link="upper"/><child link="fore"/>
    <origin xyz="0 0 0.5"/><axis xyz="0 1 0"/><limit lower="-2" upper="2" effort="50" velocity="5"/></joint>
  <joint name="tip_fixed" type="fixed"><parent link="fore"/><child link="tip"/><origin xyz="0 0 0.5"/></joint>
  <joint name="plate_fixed" type="fixed"><parent link="base"/><child link="plate"/></joint>
</robot>"""
PD = {"kind": "pd", "kp": {"shoulder": 50.0, "elbow": 50.0}, "kd": {"shoulder": 2.0, "elbow": 2.0}}
REACH = {"link": "tip", "workspace_low_m": [0.2, -0.1, 0.3], "workspace_high_m": [0.5, 0.1, 0.7]}


def arm(reach: object = None, **meta):
    table = {"actuator": PD, **meta}
    if reach is not None:
        table["reach"] = reach
    return build_robot(parse_urdf(ARM), table, "arm/robot.toml")


def test_the_reach_table_is_read_into_the_robot():
    spec = arm({**REACH, "point_m": [0.0, 0.0, 0.05]}).reach
    assert spec.link == "tip" and spec.point_m == (0.0, 0.0, 0.05)
    assert spec.workspace_low_m == (0.2, -0.1, 0.3) and spec.workspace_high_m == (0.5, 0.1, 0.7)
    assert arm({k: v for k, v in REACH.items()}).reach.point_m == (0.0, 0.0, 0.0)
    assert arm().reach is None


def test_the_panda_ships_its_reach_table():
    """The numbers the hard-coded PandaReach used before the table existed."""
    spec = robots.load("panda").reach
    assert spec.link == "panda_link8" and spec.point_m == (0.0, 0.0, 0.0)
    assert spec.workspace_low_m == (0.35, -0.25, 0.25) and spec.workspace_high_m == (0.6, 0.25, 0.6)


@pytest.mark.parametrize(
    ("reach", "message"),
    [
        ({**REACH, "tcp": 1}, "[reach] takes link (required)"),
        ({k: v for k, v in REACH.items() if k != "link"}, "[reach] takes link (required)"),
        ({**REACH, "link": "hand"}, "reach.link names unknown link 'hand'"),
        ({**REACH, "link": "plate"}, "reach.link 'plate' is not moved by any joint"),
        ({**REACH, "link": "base"}, "reach.link 'base' is not moved by any joint"),
        ({**REACH, "workspace_high_m": [0.5, -0.1, 0.7]}, "reach.workspace_low_m [0.2, -0.1, 0.3] must be below"),
        ({**REACH, "workspace_low_m": [0.2, 0.1]}, "reach.workspace_low_m must be a list of 3 finite numbers"),
        ({**REACH, "point_m": [0, 0, "x"]}, "reach.point_m must be a list of 3 finite numbers"),
        ({"link": "tip", "workspace_low_m": [0, 0, 0]}, "[reach] needs workspace_low_m and workspace_high_m"),
        ("tip", "[reach] takes link (required)"),
    ],
)
def test_a_bad_reach_table_is_one_line_naming_the_key(reach, message):
    with pytest.raises(robots.RobotError) as info:
        arm(reach)
    text = str(info.value)
    assert message in text and text.startswith("arm/robot.toml: ") and "\n" not in text


def test_a_floating_base_takes_no_reach_table():
    folder = ROBOTS_DIR / "go1"
    meta = read_toml(folder / "robot.toml", robots.RobotError)
    urdf = load_urdf(folder / meta.get("urdf", "go1.urdf"))
    with pytest.raises(robots.RobotError, match=r"\[reach\] needs a fixed base"):
        build_robot(urdf, {**meta, "reach": {**REACH, "link": "FL_calf"}}, "go1/robot.toml")
