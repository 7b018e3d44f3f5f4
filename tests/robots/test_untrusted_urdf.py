"""A URDF from a stranger is untrusted input: it never makes the pipeline read a file outside its own
folder (or the package it names), and a malformed one is one error line, never a traceback."""

from __future__ import annotations

import subprocess
import sys

import pytest

import robots
from robots import RobotError
from tests.support import rod

JOINT = (
    '<joint name="j" type="revolute"><parent link="base"/><child link="l"/><axis xyz="0 1 0"/>'
    '<limit lower="-1" upper="1" effort="5" velocity="5"/></joint>'
)


def with_mesh(filename: str, tag: str = "mesh") -> str:
    if tag == "texture":
        visual = f'<visual><geometry><box size="1 1 1"/></geometry><material name="m"><texture filename="{filename}"/></material></visual>'
    else:
        visual = f'<visual><geometry><mesh filename="{filename}"/></geometry></visual>'
    return f'<robot name="r"><link name="base"/><link name="l">{rod()}{visual}</link>{JOINT}</robot>'


@pytest.fixture
def package(tmp_path):
    """A package folder my_pkg holding urdf/r.urdf, with a secret file beside the package."""
    (tmp_path / "my_pkg" / "urdf").mkdir(parents=True)
    (tmp_path / "my_pkg" / "meshes").mkdir()
    (tmp_path / "my_pkg" / "meshes" / "ok.stl").write_text("solid x\nendsolid x\n")
    (tmp_path / "secret.stl").write_text("solid secret\nendsolid secret\n")
    return tmp_path / "my_pkg"


@pytest.mark.parametrize(
    ("filename", "message"),
    [
        ("package://my_pkg/../../secret.stl", "escapes package 'my_pkg'"),
        ("package://my_pkg/../../../../../../etc/passwd", "escapes package 'my_pkg'"),
        ("package://../secret.stl", "escapes package '..'"),
        ("package://my_pkg//etc/passwd", "escapes package 'my_pkg'"),
        ("../../secret.stl", "is outside the URDF's folder"),
        ("file:///etc/passwd", "is outside the URDF's folder"),
        ("/etc/passwd", "is outside the URDF's folder"),
    ],
)
@pytest.mark.parametrize("tag", ["mesh", "texture"])
def test_a_path_that_escapes_is_refused_naming_link_and_path(package, filename, message, tag):
    path = package / "urdf" / "r.urdf"
    path.write_text(with_mesh(filename, tag))
    with pytest.raises(RobotError) as info:
        robots.robot_from_urdf(path)
    text = str(info.value)
    assert f"link 'l': {tag} {filename!r}" in text and message in text and "\n" not in text


def test_a_symbolic_link_out_of_the_folder_is_refused(package):
    (package / "urdf" / "link.stl").symlink_to(package.parent / "secret.stl")
    path = package / "urdf" / "r.urdf"
    path.write_text(with_mesh("link.stl"))
    with pytest.raises(RobotError, match=r"mesh 'link.stl' resolves to .*secret.stl, outside"):
        robots.robot_from_urdf(path)


def test_a_folder_named_like_the_package_is_not_a_package(tmp_path):
    """package://etc/passwd must not find /etc by walking up from the URDF: only the URDF's own package,
    ROS packages (a package.xml) beside it, ROS_PACKAGE_PATH and installed packages are searched."""
    (tmp_path / "other" / "meshes").mkdir(parents=True)
    (tmp_path / "other" / "meshes" / "m.stl").write_text("solid x\nendsolid x\n")
    (tmp_path / "robot").mkdir()
    path = tmp_path / "robot" / "r.urdf"
    path.write_text(with_mesh("package://other/meshes/m.stl"))
    assert robots.robot_from_urdf(path).urdf.meshes == {}
    (tmp_path / "other" / "package.xml").write_text("<package/>")
    assert robots.robot_from_urdf(path).urdf.meshes == {"l/visual/0": str((tmp_path / "other/meshes/m.stl").resolve())}


@pytest.mark.parametrize(
    "filename", ["package://my_pkg/meshes/ok.stl", "../meshes/ok.stl", "package://my_pkg/urdf/../meshes/ok.stl"]
)
def test_paths_inside_the_package_still_resolve(package, filename):
    (package / "package.xml").write_text("<package/>")  # a ROS package: urdf/ beside meshes/
    path = package / "urdf" / "r.urdf"
    path.write_text(with_mesh(filename))
    assert robots.robot_from_urdf(path).urdf.meshes == {"l/visual/0": str((package / "meshes" / "ok.stl").resolve())}


def test_the_shipped_go1_still_finds_its_meshes_in_example_robot_data():
    meshes = robots.load("go1").urdf.meshes
    assert meshes and all("example-robot-data" in p and p.endswith(".dae") for p in meshes.values())


MALFORMED = {
    "syntax": "<robot name='r'><link name='base'>",
    "nan_origin": with_mesh("x.stl").replace('<axis xyz="0 1 0"/>', '<origin xyz="nan 0 0"/><axis xyz="0 1 0"/>'),
    "inf_box": with_mesh("x.stl").replace(
        "<visual>", '<collision><geometry><box size="inf 1 1"/></geometry></collision><visual>'
    ),
    "no_joint_type": with_mesh("x.stl").replace(' type="revolute"', ""),
    "no_child": with_mesh("x.stl").replace('<child link="l"/>', ""),
    "deep": with_mesh("x.stl").replace("</robot>", "<a>" * 5000 + "</a>" * 5000 + "</robot>"),
    "entity": "<!DOCTYPE r [<!ENTITY x SYSTEM 'file:///etc/passwd'>]><robot name='r'><link name='base'>&x;</link></robot>",
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_a_malformed_urdf_is_one_line_on_the_command_line(tmp_path, case):
    path = tmp_path / "bad.urdf"
    path.write_text(MALFORMED[case])
    result = subprocess.run(
        [sys.executable, "-m", "pipeline", "robots", "--urdf", str(path)], capture_output=True, text=True
    )
    assert result.returncode == 2, result.stdout
    assert "Traceback" not in result.stderr and len(result.stderr.strip().splitlines()) == 1
    assert result.stderr.startswith(f"error: {path}")


def test_non_utf8_and_oversized_files_are_one_line(tmp_path, monkeypatch):
    path = tmp_path / "bad.urdf"
    path.write_bytes(b"\xff\xfe<robot/>")
    with pytest.raises(RobotError, match="cannot read URDF"):
        robots.robot_from_urdf(path)
    monkeypatch.setattr(robots.urdf, "MAX_URDF_BYTES", 10)
    path.write_text(with_mesh("x.stl"))
    with pytest.raises(RobotError, match="too large for a URDF"):
        robots.robot_from_urdf(path)
