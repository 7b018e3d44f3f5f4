"""Mimic joints and locked joints in the URDF layer: a mimic is a derived coordinate (folded into the
joint it follows), a locked joint a fixed joint at its position; bad input is one RobotError line."""

from __future__ import annotations

import math
import textwrap

import numpy as np
import pinocchio as pin
import pytest

from robots.model import build_robot
from robots.urdf import Mimic, RobotError, parse_urdf
from tests.support import rod

GEAR = 0.5
"""The mimic's multiplier in ``mimic_urdf`` (its offset: OFFSET)."""
OFFSET = 0.1


def mimic_urdf(mimic: str | None = None, mimic_type: str = "revolute", extra: str = "") -> str:
    """An arm (shoulder, elbow) with a finger that mimics the elbow (finger = GEAR elbow + OFFSET), a
    link below the finger on a joint of its own (wrist), and a side slider."""
    mimic = mimic if mimic is not None else f'<mimic joint="elbow" multiplier="{GEAR}" offset="{OFFSET}"/>'
    return textwrap.dedent(
        f"""\
        <robot name="mimic_arm">
          <link name="base"/>
          <link name="upper">{rod(1.0)}</link>
          <link name="fore">{rod(0.6, 0.2, 0.01)}</link>
          <link name="finger">{rod(0.2, 0.05, 0.002)}</link>
          <link name="tip">{rod(0.1, 0.05, 0.001)}</link>
          <link name="slider">{rod(0.5, 0.05, 0.01)}</link>
          <joint name="shoulder" type="revolute"><parent link="base"/><child link="upper"/><axis xyz="0 1 0"/>
            <limit lower="-2" upper="2" effort="30" velocity="5"/><dynamics damping="0.05"/></joint>
          <joint name="elbow" type="revolute"><parent link="upper"/><child link="fore"/><origin xyz="0 0 0.5"/>
            <axis xyz="0 1 0"/><limit lower="-1.5" upper="1.5" effort="20" velocity="5"/>
            <dynamics damping="0.02" friction="0.01"/></joint>
          <joint name="finger_joint" type="{mimic_type}"><parent link="fore"/><child link="finger"/>
            <origin xyz="0 0.05 0.4" rpy="0.2 0 0"/><axis xyz="1 0 0"/>
            <limit lower="-0.5" upper="0.6" effort="5" velocity="5"/><dynamics damping="0.04" friction="0.02"/>{mimic}</joint>
          <joint name="wrist" type="revolute"><parent link="finger"/><child link="tip"/><origin xyz="0 0 0.1"/>
            <axis xyz="0 0 1"/><limit lower="-1" upper="1" effort="5" velocity="5"/></joint>
          <joint name="side" type="prismatic"><parent link="base"/><child link="slider"/><origin xyz="0 0.3 0"/>
            <axis xyz="1 0 0"/><limit lower="-0.4" upper="0.4" effort="20" velocity="2"/></joint>
          {extra}
        </robot>
        """
    )


def test_a_mimic_joint_is_a_derived_coordinate_folded_into_the_joint_it_follows():
    robot = build_robot(parse_urdf(mimic_urdf()), {}, "inline")  # today: RobotError "uses <mimic>"
    assert robot.joint_names == ("shoulder", "elbow", "wrist", "side")
    (finger,) = robot.mimic_joints
    assert finger.mimic == Mimic("elbow", GEAR, OFFSET)
    elbow = robot.joints[1]
    # The finger's range [-0.5, 0.6] is elbow in [(-0.5 - 0.1) / 0.5, (0.6 - 0.1) / 0.5] = [-1.2, 1.0].
    assert (elbow.lower, elbow.upper) == pytest.approx((-1.2, 1.0), abs=1e-15)
    assert elbow.damping == pytest.approx(0.02 + GEAR**2 * 0.04, abs=1e-15)
    assert elbow.friction == pytest.approx(0.01 + GEAR * 0.02, abs=1e-15)
    assert (finger.lower, finger.upper, finger.damping, finger.friction) == (-math.inf, math.inf, 0.0, 0.0)
    assert "finger_joint" not in robot.actuated
    q = np.array([[0.3, -0.8, 0.2, 0.1]])
    assert robot.mimic_positions(q) == pytest.approx(np.array([[GEAR * -0.8 + OFFSET]]))
    assert robot.mimic_velocities(q) == pytest.approx(np.array([[GEAR * -0.8]]))


def test_the_physics_urdf_of_a_mimic_robot_reads_back_the_same():
    model = parse_urdf(mimic_urdf())
    again = parse_urdf(model.physics_urdf)
    assert again.joints == model.joints
    assert again.physics_urdf == model.physics_urdf


@pytest.mark.parametrize(
    ("mimic", "mimic_type", "message"),
    [
        ('<mimic joint="elbw"/>', "revolute", "mimics 'elbw', which is not a joint"),
        ('<mimic joint="finger_joint"/>', "revolute", "mimics itself"),
        ('<mimic joint="elbow"/>', "continuous", "only revolute and prismatic joints can mimic"),
        ('<mimic joint="elbow" multiplier="0"/>', "revolute", "multiplier 0"),
        ('<mimic joint="elbow" multiplier="x"/>', "revolute", "mimic multiplier"),
        ('<mimic joint="elbow" offset="5"/>', "revolute", "no position to take"),
        ("<mimic/>", "revolute", "without joint="),
    ],
)
def test_a_bad_mimic_is_one_robot_error_line(mimic, mimic_type, message):
    with pytest.raises(RobotError, match=message) as info:
        parse_urdf(mimic_urdf(mimic, mimic_type))
    assert "\n" not in str(info.value)


def test_a_mimic_chain_is_one_robot_error_line():
    chained = mimic_urdf().replace(
        '<axis xyz="0 0 1"/><limit', '<axis xyz="0 0 1"/><mimic joint="finger_joint"/><limit'
    )
    with pytest.raises(RobotError, match="itself a mimic of 'elbow': mimic chains are not supported") as info:
        parse_urdf(chained)
    assert "\n" not in str(info.value)


def test_a_mimic_of_a_fixed_joint_is_refused():
    text = mimic_urdf(
        '<mimic joint="mount"/>',
        extra='<link name="cam"/><joint name="mount" type="fixed"><parent link="base"/><child link="cam"/></joint>',
    )
    with pytest.raises(RobotError, match="a fixed joint; only revolute and prismatic"):
        parse_urdf(text)


@pytest.mark.parametrize(
    "meta",
    [
        {"actuator": {"joints": ["elbow", "finger_joint"]}},
        {"default_pose": {"finger_joint": 0.1}},
        {"actuator": {"torque_limit": {"finger_joint": 1.0}}},
    ],
)
def test_a_mimic_joint_takes_no_command_or_pose(meta):
    with pytest.raises(RobotError, match="'finger_joint', a mimic of 'elbow'"):
        build_robot(parse_urdf(mimic_urdf()), meta, "robot.toml")


# --- locked joints


def _link_placements(urdf_text: str, joint_pos: dict[str, float]) -> dict[str, pin.SE3]:
    """World placement of every link of a URDF at the given joint positions (others 0), by Pinocchio."""
    model = pin.buildModelFromXML(urdf_text)
    data = model.createData()
    q = pin.neutral(model)
    for name, value in joint_pos.items():
        q[model.idx_qs[model.getJointId(name)]] = value
    pin.framesForwardKinematics(model, data, q)
    return {f.name: data.oMf[k].copy() for k, f in enumerate(model.frames) if f.type == pin.FrameType.BODY}


@pytest.mark.parametrize(("joint", "value"), [("elbow", 0.7), ("side", -0.25), ("shoulder", -2.0)])
def test_a_locked_joint_is_a_fixed_joint_with_its_position_in_the_childs_origin(joint, value):
    plain = parse_urdf(mimic_urdf(""))  # no mimic: the unlocked robot to compare with
    robot = build_robot(plain, {"locked_joints": {joint: value}}, "robot.toml")
    assert joint not in robot.joint_names
    assert next(j for j in robot.urdf.joints if j.name == joint).type == "fixed"
    others = {"shoulder": 0.3, "elbow": -0.4, "finger_joint": 0.2, "wrist": 0.5, "side": 0.1}
    locked = _link_placements(robot.urdf.physics_urdf, {k: v for k, v in others.items() if k != joint})
    expected = _link_placements(plain.physics_urdf, {**others, joint: value})
    for link, placement in expected.items():
        assert np.allclose(locked[link].homogeneous, placement.homogeneous, rtol=0.0, atol=1e-12), link


def test_locking_the_joint_a_mimic_follows_locks_the_mimic_too():
    robot = build_robot(parse_urdf(mimic_urdf()), {"locked_joints": {"elbow": 0.4}}, "robot.toml")
    assert robot.joint_names == ("shoulder", "wrist", "side")
    assert not robot.mimic_joints
    fixed = {j.name for j in robot.urdf.joints if j.type == "fixed"}
    assert {"elbow", "finger_joint"} <= fixed
    locked = _link_placements(robot.urdf.physics_urdf, {})
    expected = _link_placements(
        parse_urdf(mimic_urdf("")).physics_urdf, {"elbow": 0.4, "finger_joint": GEAR * 0.4 + OFFSET}
    )
    assert np.allclose(locked["tip"].homogeneous, expected["tip"].homogeneous, rtol=0.0, atol=1e-12)


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ({"elbw": 0.1}, "locked_joints names unknown joint 'elbw'"),
        ({"elbow": 1.2}, r"locked_joints.elbow = 1.2 is outside the joint limits \[-1.2, 1\]"),
        ({"side": -0.5}, "outside the joint limits"),
        ({"elbow": "0.1"}, "must be a finite number"),
        ({"elbow": True}, "must be a finite number"),
        ({"finger_joint": 0.1}, "'finger_joint' mimics 'elbow'; lock 'elbow'"),
        ({"mount": 0.0}, "'mount' is a fixed joint already"),
    ],
)
def test_a_bad_locked_joint_is_one_robot_error_line(table, message):
    extra = '<link name="cam"/><joint name="mount" type="fixed"><parent link="base"/><child link="cam"/></joint>'
    with pytest.raises(RobotError, match=message) as info:
        build_robot(parse_urdf(mimic_urdf(extra=extra)), {"locked_joints": table}, "robot.toml")
    assert "\n" not in str(info.value)


def test_locked_joints_must_be_a_table():
    with pytest.raises(RobotError, match=r"\[locked_joints\] must be a table"):
        build_robot(parse_urdf(mimic_urdf()), {"locked_joints": ["elbow"]}, "robot.toml")
