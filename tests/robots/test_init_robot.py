"""init-robot: a robot.toml for a user's URDF that loads as is, every guess following its stated rule."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest

import robots
from pipeline import cli
from pipeline.init_robot import MAX_DAMPING_STEP, OMEGA_RAD_S, ZETA, init_robot
from pipeline.sim.kinematics import PointKinematics
from pipeline.sim.reference import RigidBodyReference
from robots import RobotError
from robots.model import load_robot_dir
from robots.urdf import load_urdf
from robots.urdf_copy import copy_urdf
from tests.support import ERD, REPO

UR5 = ERD / "ur_description" / "urdf" / "ur5_robot.urdf"
UR5_JOINTS = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
)


def test_the_ur5_gets_a_robot_toml_that_loads_as_is(tmp_path):
    path, robot = init_robot(UR5, tmp_path / "ur5")
    assert path == tmp_path / "ur5" / "robot.toml" and (tmp_path / "ur5" / "ur5.urdf").is_file()
    again = load_robot_dir(tmp_path / "ur5")  # what train and evaluate load
    assert again == robot and robot.name == "ur5" and robot.joint_names == UR5_JOINTS
    assert robot.actuator_kind == "pd" and robot.actuated == UR5_JOINTS and not robot.floating_base
    assert robot.torque_limit == (150.0, 150.0, 150.0, 28.0, 28.0, 28.0)  # the URDF's efforts
    text = path.read_text()
    assert text.count("# REVIEW:") >= 3  # gains, default pose, reach
    for joint in UR5_JOINTS:  # limits as comments
        assert f"#   {joint}" in text


def test_gains_follow_the_stated_rule_and_keep_the_damping_step_stable(tmp_path):
    _, robot = init_robot(UR5, tmp_path / "ur5")
    mass = RigidBodyReference(robot).joint_inertia(np.array(robot.default_pose))
    m, kp, kd = np.diag(mass), np.array(robot.kp), np.array(robot.kd)
    omega = np.sqrt(kp / m)
    np.testing.assert_allclose(omega, omega[0], rtol=1e-3)  # one bandwidth for every joint
    assert omega[0] <= OMEGA_RAD_S * (1 + 1e-3)
    np.testing.assert_allclose(kd, 2 * ZETA * m * omega, rtol=1e-3)
    step = robot.timestep_s * np.max(np.linalg.eigvals(np.linalg.solve(mass, np.diag(kd))).real)
    assert step <= MAX_DAMPING_STEP * (1 + 1e-3)
    assert np.all(robot.timestep_s * kd / m < 1)


def test_the_panda_urdf_alone_gives_back_its_hand_set_reach(tmp_path):
    """The workspace rule is calibrated on the Panda: its URDF alone gives the box PandaReach used."""
    _, robot = init_robot(REPO / "robots" / "panda" / "panda.urdf", tmp_path / "panda")
    spec = robot.reach
    assert spec.link == "panda_link8"
    np.testing.assert_allclose(spec.workspace_low_m, [0.35, -0.25, 0.25], atol=0.01)
    np.testing.assert_allclose(spec.workspace_high_m, [0.6, 0.25, 0.6], atol=0.01)
    # The damping bound lowered omega here (joints 1 and 3 aligned at the zero pose): still the rule.
    mass = RigidBodyReference(robot).joint_inertia(np.array(robot.default_pose))
    step = robot.timestep_s * np.max(np.linalg.eigvals(np.linalg.solve(mass, np.diag(robot.kd))).real)
    assert step == pytest.approx(MAX_DAMPING_STEP, rel=1e-3)


def test_the_ur5_end_effector_is_a_tip_of_its_longest_chain_and_the_box_is_in_reach(tmp_path):
    _, robot = init_robot(UR5, tmp_path / "ur5", pose={"shoulder_lift_joint": -1.2, "elbow_joint": 1.8})
    spec = robot.reach
    assert spec.link in ("ee_link", "tool0")  # both fixed to wrist_3_link, six joints from the root
    assert robot.default_pose[1:3] == (-1.2, 1.8)
    shoulder = PointKinematics(robot, "shoulder_link")(np.zeros((1, 6)))[0]
    corners = np.array(np.meshgrid(*zip(spec.workspace_low_m, spec.workspace_high_m, strict=True))).reshape(3, -1).T
    rng = np.random.default_rng(0)
    q = rng.uniform(-np.pi, np.pi, (4096, 6))
    reach = np.linalg.norm(PointKinematics(robot, spec.link)(q) - shoulder, axis=1).max()
    assert np.linalg.norm(corners - shoulder, axis=1).max() < reach


def test_a_floating_base_gets_feet_and_no_reach(tmp_path):
    path, robot = init_robot(ERD / "go1_description" / "urdf" / "go1.urdf", tmp_path / "go1", floating=True)
    assert robot.floating_base and robot.reach is None
    assert sorted(robot.foot_names) == ["FL_foot", "FR_foot", "RL_foot", "RR_foot"]
    meta = tomllib.loads(path.read_text())
    assert meta["base"] == {"floating": True} and sorted(meta["feet"]["links"]) == sorted(robot.foot_names)
    assert "# REVIEW: the leaf links with a sphere collision" in path.read_text()
    assert all(k > 0 for k in robot.kp + robot.kd)


def test_an_existing_robot_toml_is_kept_unless_forced(tmp_path, capsys):
    out = tmp_path / "ur5"
    argv = ["init-robot", "--urdf", str(UR5), "--out", str(out)]
    assert cli.main(argv) == 0
    (out / "robot.toml").write_text((out / "robot.toml").read_text() + "# my edit\n")
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert "robot.toml: exists; pass --force" in err and len(err.strip().splitlines()) == 1
    assert (out / "robot.toml").read_text().endswith("# my edit\n")
    assert cli.main([*argv, "--force", "--pose", "elbow_joint=1.0"]) == 0
    assert "# my edit" not in (out / "robot.toml").read_text()
    assert load_robot_dir(out).default_pose[2] == 1.0


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--pose", "elbow_joint=bent"], "--pose: expected JOINT=VALUE"),
        (["--pose", "knee=1"], "default_pose names unknown joint(s): knee"),
        (["--pose", "elbow_joint=4"], "default_pose.elbow_joint = 4 is outside the joint limits"),
        (["--name", "my robot"], "robot name 'my robot'"),
    ],
)
def test_bad_arguments_are_one_line(tmp_path, capsys, extra, message):
    assert cli.main(["init-robot", "--urdf", str(UR5), "--out", str(tmp_path / "ur5"), *extra]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1


def test_a_package_uri_names_the_urdf_and_package_meshes_are_left_as_they_are(tmp_path):
    uri = "package://example-robot-data/robots/ur_description/urdf/ur5_robot.urdf"
    path, _ = init_robot(uri, tmp_path / "ur5")
    assert f'source = "URDF: {uri}"' in path.read_text()
    copied = (tmp_path / "ur5" / "ur5.urdf").read_text()
    assert copied == UR5.read_text()  # its package:// meshes resolve from anywhere: copied byte for byte
    assert load_urdf(tmp_path / "ur5" / "ur5.urdf").meshes == load_urdf(UR5).meshes


def _ros_package(tmp_path):
    """A ROS package my_arm/ (package.xml, urdf/arm.urdf naming ../meshes/link.stl)."""
    pkg = tmp_path / "ws" / "my_arm"
    (pkg / "meshes").mkdir(parents=True)
    (pkg / "urdf").mkdir()
    (pkg / "package.xml").write_text("<package><name>my_arm</name></package>")
    (pkg / "meshes" / "link.stl").write_text("solid x\nendsolid x\n")
    text = UR5.read_text().replace(
        "package://example-robot-data/robots/ur_description/meshes/ur5/visual/base.dae", "../meshes/link.stl"
    )
    (pkg / "urdf" / "arm.urdf").write_text(text)
    return pkg / "urdf" / "arm.urdf"


def test_a_mesh_that_would_not_resolve_from_the_copy_is_copied_beside_it(tmp_path):
    """Before: the copy kept '../meshes/link.stl', which robots.urdf refuses outside a package."""
    source = _ros_package(tmp_path)
    _, robot = init_robot(source, tmp_path / "robot" / "arm")
    folder = tmp_path / "robot" / "arm"
    assert (folder / "meshes" / "link.stl").read_text() == (source.parent.parent / "meshes" / "link.stl").read_text()
    assert 'filename="meshes/link.stl"' in (folder / "arm.urdf").read_text()
    original, copied = load_urdf(source).meshes, load_urdf(folder / "arm.urdf").meshes
    assert copied.keys() == original.keys()
    assert copied["base_link/visual/0"] == str((folder / "meshes" / "link.stl").resolve())


def test_a_policy_copy_drops_such_meshes_and_still_loads(tmp_path):
    source = _ros_package(tmp_path)
    dest = tmp_path / "policy" / "robot.urdf"
    dest.parent.mkdir()
    assert copy_urdf(source, dest) == 1
    assert 'filename="link.stl"' in dest.read_text()
    model = load_urdf(dest)
    assert "base_link/visual/0" not in model.meshes and model.joints == load_urdf(source).joints


def test_a_urdf_without_movable_joints_is_refused(tmp_path):
    urdf = tmp_path / "rock.urdf"
    urdf.write_text('<robot name="rock"><link name="base"/></robot>')
    with pytest.raises(RobotError, match="no movable joint"):
        init_robot(urdf, tmp_path / "rock")


def test_a_robot_folder_outside_robots_is_found_by_path_or_by_name_and_folder(tmp_path):
    folder = tmp_path / "my_robots" / "ur5"
    _, robot = init_robot(UR5, folder)
    assert robots.resolve(f"{folder}/") == robot  # --robot my_robots/ur5/ (parity)
    assert robots.load("ur5", folder) == robot  # [experiment] robot + robot_dir
    with pytest.raises(RobotError, match="the robot is named 'ur5', not 'ur10'"):
        robots.load("ur10", folder)
    with pytest.raises(RobotError, match="no robot.toml"):
        robots.load("ur5", tmp_path)
    with pytest.raises(RobotError, match="unknown robot 'ur5'"):
        robots.load("ur5")  # not registered: only its folder names it
