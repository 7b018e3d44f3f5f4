"""--repair: defective link inertias are refused by default and, on request, replaced by a solid of
the link's mass sized from its collision geometry, the same in the parsed model and the physics URDF."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

import robots
from pipeline.sim import make_simulator
from pipeline.sim.base import JointState
from robots import RobotError
from robots.repair import FALLBACK_RADIUS_M, mesh_vertices
from robots.urdf import parse_urdf
from tests.support import ERD

JOINT = (
    '<joint name="j" type="revolute"><parent link="base"/><child link="l"/><origin xyz="0 0 0.1"/>'
    '<axis xyz="0 1 0"/><limit lower="-1" upper="1" effort="5" velocity="5"/></joint>'
)
ZERO = '<inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/>'
NOT_PD = '<inertia ixx="1e-3" iyy="-1e-3" izz="1e-3"/>'
TRIANGLE = '<inertia ixx="1e-3" iyy="1e-3" izz="3e-3"/>'
COM = "0.01 -0.02 0.03"


def one_link(inertia: str = ZERO, geometry: str = "", extra: str = "", rpy: str = "0 0 0") -> str:
    inertial = f'<inertial><origin xyz="{COM}" rpy="{rpy}"/><mass value="2"/>{inertia}</inertial>'
    return f'<robot name="r"><link name="base"/><link name="l">{inertial}{geometry}</link>{JOINT}{extra}</robot>'


def collision(shape: str, xyz: str = "0 0 0", rpy: str = "0 0 0") -> str:
    return f'<collision><origin xyz="{xyz}" rpy="{rpy}"/><geometry>{shape}</geometry></collision>'


def box_inertia(mass: float, x: float, y: float, z: float) -> np.ndarray:
    return mass / 12 * np.diag([y * y + z * z, x * x + z * z, x * x + y * y])


def inertia_of(robot_or_model, link: str = "l") -> np.ndarray:
    model = getattr(robot_or_model, "urdf", robot_or_model)
    return np.array(next(li for li in model.inertials if li.name == link).inertia_com_kgm2)


@pytest.mark.parametrize(
    ("inertia", "defect"),
    [(ZERO, "is not positive definite"), (NOT_PD, "is not positive definite"), (TRIANGLE, "violates the triangle")],
)
def test_defective_inertia_is_refused_naming_repair(write_urdf, inertia, defect):
    with pytest.raises(RobotError, match=rf"link 'l': inertia {defect}.*--repair"):
        robots.robot_from_urdf(write_urdf(one_link(inertia, collision('<box size="0.1 0.2 0.3"/>'))))


@pytest.mark.parametrize("inertia", [ZERO, NOT_PD, TRIANGLE])
def test_repair_uses_the_collision_box_and_keeps_mass_and_com(write_urdf, inertia):
    robot = robots.robot_from_urdf(write_urdf(one_link(inertia, collision('<box size="0.1 0.2 0.3"/>'))), repair=True)
    (link,) = robot.urdf.inertials
    assert link.mass_kg == 2.0 and link.com_m == (0.01, -0.02, 0.03)
    np.testing.assert_allclose(inertia_of(robot), box_inertia(2.0, 0.1, 0.2, 0.3), rtol=1e-12)
    (note,) = [n for n in robot.urdf.notes if "--repair" in n]
    assert note.startswith("link 'l': inertia ") and "solid box 0.1 x 0.2 x 0.3 m" in note


def test_the_physics_urdf_carries_the_repaired_inertia(write_urdf):
    """Every engine loads the physics URDF: it must hold the replacement (read back without repair)."""
    robot = robots.robot_from_urdf(write_urdf(one_link(TRIANGLE, collision('<box size="0.1 0.2 0.3"/>'))), repair=True)
    reread = parse_urdf(robot.urdf.physics_urdf)
    assert reread.inertials == robot.urdf.inertials


def test_an_inertial_rotation_is_dropped_with_the_defective_inertia(write_urdf):
    text = one_link(TRIANGLE, collision('<box size="0.1 0.2 0.3"/>'), rpy="0 0 1.5707963267948966")
    robot = robots.robot_from_urdf(write_urdf(text), repair=True)
    # The replacement is built in link axes (the box's edges are along them), not the file's rotated frame.
    np.testing.assert_allclose(inertia_of(robot), box_inertia(2.0, 0.1, 0.2, 0.3), rtol=1e-12)


@pytest.mark.parametrize(
    ("geometry", "expected"),
    [
        (collision('<sphere radius="0.1"/>'), 0.4 * 2.0 * 0.01 * np.eye(3)),
        (collision('<cylinder radius="0.05" length="0.4"/>'), box_inertia(2.0, 0.1, 0.1, 0.4)),
        # Rotated a quarter turn about x, the cylinder's bounding box lies along y.
        (
            collision('<cylinder radius="0.05" length="0.4"/>', rpy="1.5707963267948966 0 0"),
            box_inertia(2.0, 0.1, 0.4, 0.1),
        ),
        # Two shapes: the bounding box of both, from -0.05 to 0.25 in x.
        (
            collision('<box size="0.1 0.1 0.1"/>') + collision('<sphere radius="0.05"/>', xyz="0.2 0 0"),
            box_inertia(2.0, 0.3, 0.1, 0.1),
        ),
    ],
)
def test_repair_sizes_the_solid_from_each_primitive(write_urdf, geometry, expected):
    robot = robots.robot_from_urdf(write_urdf(one_link(ZERO, geometry)), repair=True)
    np.testing.assert_allclose(inertia_of(robot), expected, rtol=1e-9, atol=1e-15)


def _binary_stl(vertices: np.ndarray) -> bytes:
    triangles = vertices.reshape(-1, 3, 3).astype("<f4")
    record = np.zeros(len(triangles), dtype=[("normal", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")])
    record["v"] = triangles
    return b"\0" * 80 + len(triangles).to_bytes(4, "little") + record.tobytes()


CORNERS = np.array([[-0.1, -0.2, 0.0], [0.1, 0.2, 0.0], [0.0, 0.0, 0.4]])
"""One triangle: its bounding box is 0.2 x 0.4 x 0.4 m."""


@pytest.mark.parametrize(
    ("name", "content"),
    [
        ("part.stl", _binary_stl(CORNERS)),
        (
            "part.stl",
            b"solid p\nfacet normal 0 0 1\nouter loop\n"
            + b"".join(b"vertex %.9g %.9g %.9g\n" % tuple(v) for v in CORNERS)
            + b"endloop\nendfacet\nendsolid p\n",
        ),
        ("part.obj", b"# obj\n" + b"".join(b"v %.9g %.9g %.9g\n" % tuple(v) for v in CORNERS) + b"f 1 2 3\n"),
    ],
)
def test_repair_reads_an_stl_or_obj_collision_mesh_for_its_bounding_box(tmp_path, name, content):
    (tmp_path / "meshes").mkdir()
    (tmp_path / "meshes" / name).write_bytes(content)
    np.testing.assert_allclose(mesh_vertices(tmp_path / "meshes" / name), CORNERS, atol=1e-7)
    path = tmp_path / "r.urdf"
    path.write_text(one_link(ZERO, collision(f'<mesh filename="meshes/{name}" scale="2 1 1"/>')))
    robot = robots.robot_from_urdf(path, repair=True)
    np.testing.assert_allclose(inertia_of(robot), box_inertia(2.0, 0.4, 0.4, 0.4), rtol=1e-6)


def test_without_usable_geometry_the_sphere_comes_from_the_child_joints(write_urdf, tmp_path):
    (tmp_path / "part.dae").write_text("<COLLADA/>")
    child = (
        '<link name="tip"/><joint name="tip_fixed" type="fixed"><parent link="l"/><child link="tip"/>'
        '<origin xyz="0 0.3 0.4"/></joint>'
    )
    robot = robots.robot_from_urdf(
        write_urdf(one_link(ZERO, collision('<mesh filename="part.dae"/>'), child)), repair=True
    )
    np.testing.assert_allclose(inertia_of(robot), 0.4 * 2.0 * 0.25**2 * np.eye(3), rtol=1e-12)
    (note,) = [n for n in robot.urdf.notes if "--repair" in n]
    assert "solid sphere r = 0.25 m" in note and "unread: part.dae" in note
    leaf = robots.robot_from_urdf(write_urdf(one_link(ZERO)), repair=True)
    np.testing.assert_allclose(inertia_of(leaf), 0.4 * 2.0 * FALLBACK_RADIUS_M**2 * np.eye(3), rtol=1e-12)


def test_robot_toml_opts_in_with_repair_inertia(tmp_path):
    (tmp_path / "r.urdf").write_text(one_link(TRIANGLE, collision('<box size="0.1 0.2 0.3"/>')))
    (tmp_path / "robot.toml").write_text('urdf = "r.urdf"\nrepair_inertia = true\n')
    robot = robots.model.load_robot_dir(tmp_path)
    np.testing.assert_allclose(inertia_of(robot), box_inertia(2.0, 0.1, 0.2, 0.3), rtol=1e-12)
    (tmp_path / "robot.toml").write_text('urdf = "r.urdf"\n')
    with pytest.raises(RobotError, match="--repair"):
        robots.model.load_robot_dir(tmp_path)
    (tmp_path / "robot.toml").write_text('urdf = "r.urdf"\nrepair_inertia = "yes"\n')
    with pytest.raises(RobotError, match="repair_inertia must be true or false"):
        robots.model.load_robot_dir(tmp_path)


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pipeline", *args], capture_output=True, text=True)


def test_repair_on_the_command_line(write_urdf):
    path = str(write_urdf(one_link(TRIANGLE, collision('<box size="0.1 0.2 0.3"/>'))))
    refused = _cli("robots", "--urdf", path)
    assert refused.returncode == 2 and "Traceback" not in refused.stderr
    assert len(refused.stderr.strip().splitlines()) == 1 and "--repair" in refused.stderr
    repaired = _cli("robots", "--urdf", path, "--repair")
    assert repaired.returncode == 0, repaired.stderr
    assert "note: link 'l': inertia violates the triangle inequality" in repaired.stdout
    wrong = _cli("parity", "--robot", "acrobot", "--repair")
    assert wrong.returncode == 2 and "--repair goes with --urdf" in wrong.stderr


def test_the_engines_agree_on_a_repaired_robot(write_urdf):
    """The replacement reaches every backend alike: accelerations agree as on any valid URDF."""
    text = one_link(ZERO, collision('<box size="0.1 0.2 0.3"/>', xyz="0 0 0.2"))
    robot = robots.robot_from_urdf(write_urdf(text), repair=True)
    state = JointState(np.array([[0.3], [-0.7]]), np.array([[0.5], [-1.0]]))
    torque = np.array([[0.2], [-0.4]])
    acc = {}
    for name in ("mujoco", "pinocchio", "pybullet"):
        sim = make_simulator(name, robot, 2)
        acc[name] = sim.forward_dynamics(state, torque)
        sim.close()
    np.testing.assert_allclose(acc["mujoco"], acc["pinocchio"], rtol=1e-9)
    np.testing.assert_allclose(acc["pybullet"], acc["pinocchio"], rtol=1e-3)


@pytest.mark.parametrize(
    ("urdf", "links"),
    [
        ("baxter_description/urdf/baxter.urdf", {"left_gripper", "right_gripper"}),
        ("allegro_hand_description/urdf/allegro_right_hand.urdf", {"link_3.0", "link_7.0", "link_11.0", "link_15.0"}),
    ],
)
def test_third_party_robots_load_with_repair(urdf, links):
    with pytest.raises(RobotError, match="--repair"):
        robots.robot_from_urdf(ERD / urdf)
    robot = robots.robot_from_urdf(ERD / urdf, repair=True)
    repaired = {n.split("'")[1] for n in robot.urdf.notes if "(--repair)" in n}
    assert repaired == links
    for link in robot.urdf.inertials:
        eig = np.linalg.eigvalsh(inertia_of(robot, link.name))
        assert eig[0] > 0 and eig[0] + eig[1] >= eig[2] * (1 - 1e-9)
