"""Legged robots from their URDF: the Go1's quirks, feet found or named, and bad input as one line."""

from __future__ import annotations

import subprocess
import sys
import xml.etree.ElementTree as ET

import numpy as np
import pytest

import robots
from pipeline.sim.standing import stand_height_m, stand_start, stand_targets, standing_torque
from robots import RobotError
from robots.legged import legged_from_urdf, srdf_pose
from robots.model import build_robot
from robots.urdf import load_urdf, parse_urdf
from tests.support import ERD, LEGGED_ROBOTS, rod

LEG = '<joint name="{j}" type="revolute"><parent link="{p}"/><child link="{c}"/><origin xyz="{x} 0 -0.1"/><axis xyz="0 1 0"/><limit lower="-2" upper="2" effort="10" velocity="10"/></joint>'
SPHERE = '<collision><geometry><sphere radius="0.02"/></geometry></collision>'


def biped(foot_collision: str = SPHERE, root: str = '<link name="base"/>', root_joint: str | None = None) -> str:
    """A dummy massless root, a trunk, two one-joint legs ending in foot links."""
    root_joint = root_joint or '<joint name="fix" type="fixed"><parent link="base"/><child link="trunk"/></joint>'
    links = f'<link name="trunk">{rod(5.0, 0.0, 0.05)}<collision><geometry><box size="0.3 0.2 0.1"/></geometry></collision></link>'
    for side, x in (("l", 0.1), ("r", -0.1)):
        links += (
            f'<link name="{side}_leg">{rod(0.5, -0.1, 0.01)}</link><link name="{side}_foot">{foot_collision}</link>'
        )
        links += LEG.format(j=f"{side}_hip", p="trunk", c=f"{side}_leg", x=x)
        links += f'<joint name="{side}_ankle" type="fixed"><parent link="{side}_leg"/><child link="{side}_foot"/><origin xyz="0 0 -0.2"/></joint>'
    return f'<robot name="biped">{root}{links}{root_joint}</robot>'


@pytest.mark.parametrize("name", LEGGED_ROBOTS)
def test_registered_legged_robots_load_with_feet_only_collisions(name):
    robot = robots.load(name)
    assert robot.floating_base and len(robot.feet) >= 2
    physics = ET.fromstring(robot.urdf.physics_urdf)
    colliding = [link.get("name") for link in physics.findall("link") if link.find("collision") is not None]
    assert sorted(colliding) == sorted(robot.foot_names)
    assert robot.urdf.root_link == robot.base_link
    assert all(f.radius_m > 0 for f in robot.feet)
    assert stand_height_m(robot) > 0.05


def test_go1_is_the_measured_robot():
    """GUIDE section 7: 12 joints, 13.1005 kg, four r = 0.02 m foot spheres, stand height 0.27383 m
    from kinematics; the dummy 'base' (1e-6 everywhere, singular) is read as the massless frame it is."""
    go1 = robots.load("go1")
    assert go1.n_joints == 12 and go1.base_link == "trunk"
    assert go1.mass_kg == pytest.approx(13.1005, abs=1e-4)
    assert [f.radius_m for f in go1.feet] == [0.02] * 4
    assert stand_height_m(go1) == pytest.approx(0.27383, abs=1e-5)
    assert any("'base'" in note and "massless" in note for note in go1.urdf.notes)
    assert go1.torque_limit == (23.7, 23.7, 35.55) * 4
    assert go1.default_pose[:3] == (0.0, 0.8, -1.853)


def test_standing_targets_fold_the_static_torque_into_the_pd_target():
    go1 = robots.load("go1")
    torque = standing_torque(go1)
    np.testing.assert_allclose((stand_targets(go1) - np.array(go1.default_pose)) * np.array(go1.kp), torque)
    calf = [i for i, n in enumerate(go1.joint_names) if "calf" in n]
    # Knees carry the weight: a quarter of 13.1 kg at a ~0.1 m lever is a few N·m, the same sign on every leg.
    assert np.all(torque[calf] > 2.0) and np.all(torque[calf] < 10.0)
    start = stand_start(go1, 2)
    assert start.base.pos_w.shape == (2, 3) and np.all(start.base.quat_wxyz == [1, 0, 0, 0])


def test_feet_found_automatically_or_named(write_urdf):
    path = write_urdf(biped())
    robot = legged_from_urdf(path)
    assert robot.foot_names == ("l_foot", "r_foot") and robot.base_link == "trunk"
    assert legged_from_urdf(path, feet=["r_foot"]).foot_names == ("r_foot",)


@pytest.mark.parametrize(
    ("text", "feet", "message"),
    [
        (biped(foot_collision=""), None, "no leaf link has a sphere collision"),
        (biped(), ["trunk"], "carry no sphere collision"),
        (
            biped(
                root_joint='<joint name="fix" type="fixed"><parent link="base"/><child link="trunk"/><origin xyz="0 0 0.1"/></joint>'
            ),
            None,
            "offset origin",
        ),
    ],
)
def test_bad_legged_urdf_is_one_clear_error(write_urdf, text, feet, message):
    with pytest.raises(RobotError, match=message):
        legged_from_urdf(write_urdf(text), feet=feet)


def test_a_floating_root_joint_is_a_floating_base(write_urdf):
    """URDFs written for Gazebo put a floating joint from a massless 'world' link at the root."""
    text = biped(root='<link name="world"/><link name="base"/>').replace(
        "</robot>", '<joint name="free" type="floating"><parent link="world"/><child link="base"/></joint></robot>'
    )
    model = parse_urdf(text)
    assert model.floating_root and model.root_link == "base"
    robot = build_robot(model, {}, "test")
    assert robot.floating_base and robot.base_link == "trunk"


def test_metadata_of_a_legged_robot_is_strict(write_urdf):
    model = load_urdf(write_urdf(biped()))
    for meta, message in (
        ({"feet": {"links": ["l_foot"]}}, "needs a floating base"),
        ({"base": {"floating": "yes"}}, "true or false"),
        ({"base": {"floating": True}, "ground": {"friction": -1}}, "ground.friction"),
        ({"base": {"floating": True, "height": 1}}, r"\[base\] takes only"),
    ):
        with pytest.raises(RobotError, match=message):
            build_robot(model, meta, "robot.toml")


def test_srdf_standing_pose_and_its_errors(tmp_path):
    srdf = tmp_path / "r.srdf"
    srdf.write_text(
        '<robot><group_state name="standing"><joint name="a" value="0.8"/><joint name="z" value="1"/></group_state></robot>'
    )
    assert srdf_pose(srdf, ("a", "b")) == {"a": 0.8}
    with pytest.raises(RobotError, match="no group_state named 'sitting'"):
        srdf_pose(srdf, ("a",), "sitting")
    with pytest.raises(RobotError, match="no such SRDF"):
        srdf_pose(tmp_path / "missing.srdf", ("a",))


@pytest.mark.skipif(not (ERD / "a1_description").is_dir(), reason="example-robot-data is not installed")
def test_another_quadruped_from_example_robot_data_loads_as_a_new_user_would():
    a1 = legged_from_urdf(ERD / "a1_description/urdf/a1.urdf", srdf=ERD / "a1_description/srdf/a1.srdf")
    assert a1.foot_names == ("FR_foot", "FL_foot", "RR_foot", "RL_foot")
    assert a1.default_pose[1] == 0.8 and a1.base_link == "trunk"


def test_conformance_of_a_urdf_without_feet_exits_2_with_one_line(write_urdf):
    path = write_urdf(biped(foot_collision=""))
    result = subprocess.run(
        [sys.executable, "-m", "pipeline", "conformance", "--urdf", str(path)], capture_output=True, text=True
    )
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and "--feet" in result.stderr


def test_parity_on_a_legged_robot_points_to_conformance():
    result = subprocess.run(
        [sys.executable, "-m", "pipeline", "parity", "--robot", "go1"], capture_output=True, text=True
    )
    assert result.returncode == 2 and "conformance --robot go1" in result.stderr
