"""URDF validation and sanitising: bad input is one clear line, real-world quirks load."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

import robots
from robots import RobotError
from tests.support import rod, tree_urdf

GOOD_JOINT = '<joint name="j" type="revolute"><parent link="base"/><child link="l"/><axis xyz="0 1 0"/><limit lower="-1" upper="1" effort="5" velocity="5"/></joint>'


def one_link(inertial: str, joint: str = GOOD_JOINT) -> str:
    return f'<robot name="r"><link name="base"/><link name="l">{inertial}</link>{joint}</robot>'


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("<robot name='r'><link name='base'>", "not valid XML"),
        ("<model/>", "expected <robot>"),
        (one_link('<inertial><mass value="-1"/><inertia ixx="1" iyy="1" izz="1"/></inertial>'), "non-positive mass"),
        (one_link('<inertial><mass value="0"/><inertia ixx="1" iyy="1" izz="1"/></inertial>'), "non-positive mass"),
        (
            one_link('<inertial><mass value="1"/><inertia ixx="1" iyy="-1" izz="1"/></inertial>'),
            "not positive definite",
        ),
        (one_link('<inertial><mass value="1"/><inertia ixx="1" iyy="1" izz="3"/></inertial>'), "triangle inequality"),
        (one_link('<inertial><mass value="nan"/><inertia ixx="1" iyy="1" izz="1"/></inertial>'), "finite"),
        (one_link(rod(), GOOD_JOINT.replace('link="l"', 'link="missing"')), "is not defined"),
        (
            one_link(rod(), GOOD_JOINT)[: -len("</robot>")]
            + f'<link name="m">{rod()}</link><joint name="f" type="floating"><parent link="l"/><child link="m"/></joint></robot>',
            "floating below the root",
        ),
        (one_link(rod(), GOOD_JOINT.replace('type="revolute"', 'type="planar"')), "planar"),
        (one_link(rod(), GOOD_JOINT.replace('lower="-1" upper="1"', 'lower="1" upper="-1"')), "above upper limit"),
    ],
)
def test_bad_urdf_is_one_clear_error(write_urdf, text, message):
    with pytest.raises(RobotError, match=message):
        robots.robot_from_urdf(write_urdf(text))


def test_bad_urdf_on_the_command_line_exits_2_with_one_line(write_urdf):
    path = write_urdf(one_link('<inertial><mass value="-2"/><inertia ixx="1" iyy="1" izz="1"/></inertial>'))
    for command in (["parity", "--urdf", str(path)], ["robots", "--urdf", str(path)]):
        result = subprocess.run([sys.executable, "-m", "pipeline", *command], capture_output=True, text=True)
        assert result.returncode == 2
        assert "Traceback" not in result.stderr
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and "non-positive mass -2 kg" in lines[0]


def test_missing_urdf_file_exits_2(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "pipeline", "parity", "--urdf", str(tmp_path / "nope.urdf")],
        capture_output=True,
        text=True,
    )
    assert result.returncode == 2 and "no such URDF file" in result.stderr and "Traceback" not in result.stderr


@pytest.mark.parametrize("mass", ["0", "1e-9"])
def test_massless_frame_links_are_accepted(write_urdf, mass):
    text = one_link(rod()).replace(
        "</robot>",
        f'<link name="tip"><inertial><mass value="{mass}"/><inertia ixx="0" iyy="0" izz="0" ixy="0" ixz="0" iyz="0"/></inertial></link>'
        '<joint name="tip_fixed" type="fixed"><parent link="l"/><child link="tip"/></joint></robot>',
    )
    robot = robots.robot_from_urdf(write_urdf(text))
    assert robot.link_names == ("l",)


def test_a_point_mass_is_not_positive_definite(write_urdf):
    inertial = '<inertial><mass value="0.5"/><inertia ixx="0" iyy="0" izz="0" ixy="0" ixz="0" iyz="0"/></inertial>'
    with pytest.raises(RobotError, match="not positive definite"):
        robots.robot_from_urdf(write_urdf(one_link(inertial)))


def test_equal_limits_are_treated_as_unlimited(write_urdf):
    text = one_link(rod(), GOOD_JOINT.replace('lower="-1" upper="1"', 'lower="0" upper="0"'))
    robot = robots.robot_from_urdf(write_urdf(text))
    joint = robot.joints[0]
    assert joint.type == "continuous" and joint.lower == -math.inf and joint.upper == math.inf
    assert any("equal lower and upper limits" in n for n in robot.urdf.notes)


def test_package_meshes_are_resolved_and_dropped_from_physics(tmp_path):
    package = tmp_path / "my_robot_description"
    (package / "meshes").mkdir(parents=True)
    (package / "meshes" / "link.stl").write_text("solid x\nendsolid x\n")
    (package / "urdf").mkdir()
    mesh = '<visual><geometry><mesh filename="package://my_robot_description/meshes/link.stl"/></geometry></visual>'
    missing = '<collision><geometry><mesh filename="package://elsewhere/meshes/gone.dae"/></geometry></collision>'
    path = package / "urdf" / "r.urdf"
    path.write_text(one_link(rod() + mesh + missing))
    robot = robots.robot_from_urdf(path)
    assert robot.urdf.meshes == {"l/visual/0": str((package / "meshes" / "link.stl").resolve())}
    assert "mesh" not in robot.urdf.physics_urdf


def test_canonical_joint_order_is_urdf_document_order(tree_robot):
    assert tree_robot.joint_names == ("hinge_b2", "hinge_a", "slide_b", "hinge_a2")


def test_user_urdf_gets_documented_defaults(tree_robot):
    assert tree_robot.actuator_kind == "torque"
    assert tree_robot.actuated == tree_robot.joint_names
    assert tree_robot.torque_limit == (10.0, robots.model.DEFAULT_TORQUE_LIMIT, 50.0, 10.0)
    lower, upper = tree_robot.position_limits()
    pose = np.array(tree_robot.default_pose)
    finite = np.isfinite(lower)
    assert np.all(pose[finite] > lower[finite]) and np.all(pose[finite] < upper[finite])


def test_inertial_rotation_is_applied(write_urdf):
    inertial = '<inertial><origin xyz="0 0 0" rpy="0 0 1.5707963267948966"/><mass value="1"/><inertia ixx="0.1" iyy="0.2" izz="0.25" ixy="0" ixz="0" iyz="0"/></inertial>'
    robot = robots.robot_from_urdf(write_urdf(one_link(inertial)))
    inertia = np.array(robot.urdf.inertials[0].inertia_com_kgm2)
    np.testing.assert_allclose(np.diag(inertia), [0.2, 0.1, 0.25], atol=1e-12)


def test_tree_robot_parses(write_urdf):
    assert robots.robot_from_urdf(write_urdf(tree_urdf())).n_joints == 4


@pytest.mark.parametrize("name", robots.available())
def test_registered_robot_metadata(name):
    robot = robots.load(name)
    assert set(robot.actuated) <= set(robot.joint_names)
    assert len(robot.kp) == len(robot.kd) == len(robot.torque_limit) == len(robot.actuated)
    assert robot.timestep_s > 0 and robot.decimation >= 1
    lower, upper = robot.position_limits()
    assert np.all(np.array(robot.default_pose) >= lower) and np.all(np.array(robot.default_pose) <= upper)
    assert all(li.mass_kg > 0 for li in robot.urdf.inertials)


def test_panda_has_the_published_masses():
    # Gaz et al., IEEE RA-L 2019, the masses of links 1-7.
    robot = robots.load("panda")
    masses = {li.name: li.mass_kg for li in robot.urdf.inertials}
    expected = [4.970684, 0.646926, 3.228604, 3.587895, 1.225946, 1.666555, 0.735522]
    assert [masses[f"panda_link{i}"] for i in range(1, 8)] == expected
    assert len(robot.joint_names) == 7


def test_bad_metadata_names_the_key(tmp_path):
    from robots.model import build_robot
    from robots.urdf import parse_urdf

    urdf = parse_urdf(tree_urdf())
    with pytest.raises(RobotError, match="unknown key"):
        build_robot(urdf, {"timestep": 0.01}, "meta.toml")
    with pytest.raises(RobotError, match="actuator.kind"):
        build_robot(urdf, {"actuator": {"kind": "hydraulic"}}, "meta.toml")
    with pytest.raises(RobotError, match="default_pose.slide_b"):
        build_robot(urdf, {"default_pose": {"slide_b": 5.0}}, "meta.toml")


def test_physics_urdf_is_sanitised_for_every_engine(write_urdf):
    import xml.etree.ElementTree as ET

    joints = (
        GOOD_JOINT.replace('xyz="0 1 0"', 'xyz="0 3 4"')
        + '<joint name="c" type="continuous"><parent link="l"/><child link="t"/><axis xyz="0 0 2"/>'
        '<limit lower="0" upper="0" effort="1" velocity="1"/></joint>'
        '<gazebo reference="l"><mu1>0.2</mu1></gazebo><transmission name="tr"/>'
    )
    text = one_link(rod(), joints).replace("</robot>", f'<link name="t">{rod(0.2)}</link></robot>')
    robot = robots.robot_from_urdf(write_urdf(text))
    physics = ET.fromstring(robot.urdf.physics_urdf)
    axes = {j.get("name"): j.find("axis").get("xyz") for j in physics.iter("joint")}
    assert axes == {"j": "0.0 0.6 0.8", "c": "0.0 0.0 1.0"}  # unit axes: PyBullet would scale the joint
    limit = physics.find("joint[@name='c']/limit")
    assert "lower" not in limit.attrib and "upper" not in limit.attrib and limit.get("effort") == "1"
    assert physics.find("gazebo") is None and physics.find("transmission") is None
    assert robot.urdf.root_link == "base" and robot.joint_names == ("j", "c")


def test_pd_robots_need_gains_for_every_actuated_joint():
    from robots.model import build_robot
    from robots.urdf import parse_urdf

    urdf = parse_urdf(tree_urdf())
    gains = {n: 2.0 for n in ("hinge_b2", "hinge_a", "slide_b", "hinge_a2")}
    with pytest.raises(RobotError, match="actuator.kp has no value for joint 'hinge_b2'"):
        build_robot(urdf, {"actuator": {"kind": "pd"}}, "meta.toml")
    robot = build_robot(
        urdf, {"actuator": {"kind": "pd", "joints": ["hinge_a"], "kp": {"hinge_a": 3}, "kd": {"hinge_a": 0.5}}}, "m"
    )
    assert robot.actuated == ("hinge_a",) and robot.kp == (3.0,) and robot.kd == (0.5,)
    robot = build_robot(
        urdf, {"actuator": {"kind": "pd", "kp": gains, "kd": gains, "torque_limit": {"slide_b": 7}}}, "m"
    )
    assert robot.torque_limit == (10.0, robots.model.DEFAULT_TORQUE_LIMIT, 7.0, 10.0)


def test_unspecified_default_pose_keeps_clear_of_the_limits(write_urdf):
    text = one_link(rod(), GOOD_JOINT.replace('lower="-1" upper="1"', 'lower="0.3" upper="2.3"'))
    robot = robots.robot_from_urdf(write_urdf(text))
    assert robot.default_pose == (pytest.approx(0.5),)  # 0 clipped to a tenth of the range inside
