"""Read, validate and sanitise a URDF into the one description every backend loads.

The URDF is the single source of truth for kinematics and inertia. This module turns a user's
file (which may reference meshes through ``package://`` paths, carry Gazebo tags, or have joints
whose lower and upper limits are equal) into a *physics URDF*: the same kinematic tree and
inertial parameters, with mesh geometry removed. Fixed-base dynamics take inertia from the
``<inertial>`` tags only (we never let an engine derive inertia from geometry), and contacts are
disabled in every backend, so meshes carry no physics; their resolved paths are kept for
rendering.
"""

from __future__ import annotations

import math
import os
import sys
import xml.etree.ElementTree as ET
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from robots.geometry import MOVABLE_JOINT_TYPES, axis_angle_matrices, parse_numbers, rpy_to_matrix
from robots.repair import inertia_defect, replacement_inertia

MIMIC_JOINT_TYPES = ("revolute", "prismatic")
"""Joint types that can mimic or be mimicked (one configuration entry in every engine)."""
MASSLESS_KG = 1e-6
"""At or below this, a link whose inertia entries are no larger is a massless frame (exporters write
0 or 1e-9; Unitree's dummy ``base`` link writes 1e-6 for the mass and every inertia entry)."""


MAX_URDF_BYTES = 32 * 2**20
"""Larger files are refused unread (the largest URDF of example-robot-data is 130 kB)."""


class RobotError(ValueError):
    """A robot description (URDF or metadata) that cannot be used; the message names the problem."""


@dataclass(frozen=True)
class LinkInertial:
    """A link's inertial parameters, expressed in the link frame."""

    name: str
    mass_kg: float
    com_m: tuple[float, float, float]
    """Centre of mass in the link frame."""
    inertia_com_kgm2: tuple[tuple[float, ...], ...]
    """3x3 rotational inertia about the COM, axes of the link frame."""


@dataclass(frozen=True)
class Mimic:
    """A URDF ``<mimic>``: the joint's position is ``multiplier * q(joint) + offset`` (rad or m)."""

    joint: str
    """The joint it follows: a movable, non-mimic joint (a coordinate of the robot)."""
    multiplier: float
    offset: float


@dataclass(frozen=True)
class UrdfJoint:
    name: str
    type: str
    """One of revolute, continuous, prismatic, fixed."""
    parent: str
    child: str
    lower: float
    """Position limit (rad or m); -inf when unlimited."""
    upper: float
    effort_limit: float
    """N·m or N; inf when the URDF gives none (effort <= 0)."""
    velocity_limit: float
    damping: float
    """Viscous damping from <dynamics>, N·m·s/rad or N·s/m."""
    friction: float
    """Coulomb friction from <dynamics>, N·m or N."""
    mimic: Mimic | None = None
    """Set on a mimic joint: a derived coordinate, not a degree of freedom (see ``_resolve_mimics``); its
    limits, damping and friction are folded into the joint it follows, so its own are unlimited and 0."""


@dataclass(frozen=True)
class UrdfModel:
    name: str
    path: Path | None
    joints: tuple[UrdfJoint, ...]
    """All joints, in document order."""
    inertials: tuple[LinkInertial, ...]
    """Links that carry mass, in document order."""
    root_link: str
    physics_urdf: str
    """Sanitised URDF text that every backend loads."""
    meshes: dict[str, str] = field(default_factory=dict)
    """Resolved mesh file per '<link>/<visual|collision>/<index>', for rendering."""
    notes: tuple[str, ...] = ()
    """What sanitising changed, in words."""
    collision_spheres: dict[str, tuple[tuple[float, float, float], float]] = field(default_factory=dict)
    """Per link with a sphere collision: (centre in the link frame in m, radius in m), its first one;
    the candidates for feet."""
    floating_root: bool = False
    """The file declared a floating joint at its root (removed here, with its massless parent)."""

    @property
    def movable_joints(self) -> tuple[UrdfJoint, ...]:
        """The robot's coordinates: movable joints that are no mimic (mimic joints follow one of these)."""
        return tuple(j for j in self.joints if j.type in MOVABLE_JOINT_TYPES and j.mimic is None)

    @property
    def mimic_joints(self) -> tuple[UrdfJoint, ...]:
        """Joints that follow another through a URDF ``<mimic>``, in document order."""
        return tuple(j for j in self.joints if j.mimic is not None)


def _floats(text: str | None, n: int, default: float, what: str) -> tuple[float, ...]:
    if text is None:
        return (default,) * n
    try:
        values = parse_numbers(text)
    except ValueError:
        raise RobotError(f"{what}: expected {n} numbers, got {text!r}") from None
    if len(values) != n or not all(math.isfinite(v) for v in values):
        raise RobotError(f"{what}: expected {n} finite numbers, got {text!r}")
    return values


def _attr_float(elem: ET.Element | None, key: str, default: float, what: str) -> float:
    if elem is None or elem.get(key) is None:
        return default
    return _floats(elem.get(key), 1, default, f"{what} {key}")[0]


Repair = Callable[[ET.Element, float, str], np.ndarray]
"""Given a link, its mass and its inertia's defect in words: the replacement inertia about the COM in link
axes (see :func:`_repairer`)."""
REPAIR_HINT = " (--repair, or repair_inertia = true in robot.toml, replaces it with a solid box or sphere of its mass)"


def _parse_inertial(link: ET.Element, where: str, repair: Repair | None = None) -> LinkInertial | None:
    """The link's inertial, None for a massless frame. A defective inertia (not a rigid body's) is an
    error, or with ``repair`` replaced, in the physics URDF too."""
    inertial = link.find("inertial")
    if inertial is None:
        return None
    name = link.get("name", "")
    mass_elem = inertial.find("mass")
    if mass_elem is None or mass_elem.get("value") is None:
        raise RobotError(f"{where}: link '{name}' has <inertial> without <mass value=...>")
    mass = _floats(mass_elem.get("value"), 1, 0.0, f"{where}: link '{name}' mass")[0]
    ie = inertial.find("inertia")
    if ie is None:
        raise RobotError(f"{where}: link '{name}' has <inertial> without <inertia>")
    keys = ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")
    comp = {k: _attr_float(ie, k, 0.0, f"{where}: link '{name}' inertia") for k in keys}
    if 0.0 <= mass <= MASSLESS_KG and max(abs(v) for v in comp.values()) <= MASSLESS_KG:
        # Mass 0 (or a token 1e-9 or 1e-6) with token inertia is how many real URDFs write a
        # massless frame (a flange, a tool tip, a dummy root): the same as no <inertial> at all.
        # Unitree's 1e-6 "inertia" is singular (all six entries equal), which MuJoCo refuses.
        return None
    if mass <= 0.0:
        raise RobotError(f"{where}: link '{name}' has non-positive mass {mass:g} kg")
    origin = inertial.find("origin")
    pose = {k: origin.get(k) if origin is not None else None for k in ("xyz", "rpy")}
    xyz = _floats(pose["xyz"], 3, 0.0, f"{where}: link '{name}' inertial xyz")
    rpy = _floats(pose["rpy"], 3, 0.0, f"{where}: link '{name}' inertial rpy")
    inertia = np.array(
        [
            [comp["ixx"], comp["ixy"], comp["ixz"]],
            [comp["ixy"], comp["iyy"], comp["iyz"]],
            [comp["ixz"], comp["iyz"], comp["izz"]],
        ]
    )
    defect = inertia_defect(inertia)
    if defect is None:
        rot = rpy_to_matrix(rpy)
        inertia_link_axes = rot @ inertia @ rot.T
    elif repair is None:
        raise RobotError(f"{where}: link '{name}': {defect}{REPAIR_HINT}")
    else:
        inertia_link_axes = repair(link, mass, defect)
        _write_inertia(inertial, inertia_link_axes)
    return LinkInertial(
        name,
        mass,
        xyz,
        tuple(tuple(float(v) for v in row) for row in inertia_link_axes),
    )


def _write_inertia(inertial: ET.Element, inertia_link_axes: np.ndarray) -> None:
    """Rewrite an <inertial> to hold ``inertia_link_axes``: its origin keeps the COM, loses its rotation."""
    origin = inertial.find("origin")
    if origin is not None:
        origin.set("rpy", "0 0 0")
    ie = inertial.find("inertia")
    entries = {"ixx": (0, 0), "ixy": (0, 1), "ixz": (0, 2), "iyy": (1, 1), "iyz": (1, 2), "izz": (2, 2)}
    for key, index in entries.items():
        ie.set(key, repr(float(inertia_link_axes[index])))


def _repairer(root: ET.Element, where: str, urdf_dir: Path, notes: list[str]) -> Repair:
    """The Repair of ``--repair`` (robots.repair: a solid of the link's mass sized from its collision
    geometry, else from its child joints' offsets); each replacement is added to ``notes``."""
    offsets: dict[str, list[tuple[float, ...]]] = {}

    def child_offsets(link_name: str) -> list[tuple[float, ...]]:
        if not offsets:  # read on first use: joint origins are not otherwise parsed
            for je in root.findall("joint"):
                parent, origin = je.find("parent"), je.find("origin")
                xyz = origin.get("xyz") if origin is not None else None
                what = f"{where}: joint '{je.get('name')}' origin xyz"
                parent_name = parent.get("link") if parent is not None else ""
                offsets.setdefault(parent_name, []).append(_floats(xyz, 3, 0.0, what))
        return offsets.get(link_name, [])

    def repair(link: ET.Element, mass_kg: float, defect: str) -> np.ndarray:
        name = link.get("name")
        inertia, solid = replacement_inertia(
            link, mass_kg, child_offsets(name), lambda filename: _mesh_file(filename, urdf_dir, where, name)
        )
        notes.append(f"link '{name}': {defect}; replaced by a {solid}, same mass {mass_kg:g} kg and COM (--repair)")
        return inertia

    return repair


def _package_roots(pkg: str, urdf_dir: Path) -> list[Path]:
    """The folders that may be package ``pkg``, in search order."""
    roots = []
    for entry in (Path(p) for p in os.environ.get("ROS_PACKAGE_PATH", "").split(os.pathsep) if p):
        roots += [entry / pkg, *([entry] if entry.name == pkg else [])]
    for folder in (urdf_dir, *urdf_dir.parents):
        if folder.name == pkg:
            roots.append(folder)  # the package the URDF is in
        elif _is_file(folder / pkg / "package.xml"):
            roots.append(folder / pkg)  # a ROS package beside it (a workspace), never any folder named pkg
    # The example-robot-data wheel (a dependency) installs its packages under cmeel.prefix/share,
    # where the shipped Go1's package://example-robot-data/... visual meshes live.
    roots += [Path(p) / "cmeel.prefix" / "share" / pkg for p in sys.path if p.endswith("site-packages")]
    return roots


def _own_roots(urdf_dir: Path) -> list[Path]:
    """Where a relative or file:// mesh may be: the URDF's folder, and the ROS package holding it
    (the nearest folder above with a package.xml), for the common ``urdf/`` beside ``meshes/``."""
    above = [f for f in urdf_dir.parents if _is_file(f / "package.xml")][:1]
    return [urdf_dir, *above]


def _is_file(path: Path) -> bool:
    try:
        return path.is_file()
    except (OSError, ValueError):  # a name too long for the file system, or with a NUL byte
        return False


def _found_inside(candidate: Path, root: Path, filename: str) -> Path | None:
    """``candidate`` resolved when it is a file, None when not; RobotError when it resolves (through a
    symbolic link) outside ``root``."""
    if not _is_file(candidate):
        return None
    resolved, root = candidate.resolve(), root.resolve()
    if not resolved.is_relative_to(root):
        raise RobotError(f"{filename!r} resolves to {resolved}, outside {root}")
    return resolved


def resolve_mesh_path(filename: str, urdf_dir: Path) -> Path | None:
    """The file a URDF's mesh (or texture) names: package://pkg/rel, file:///abs or a path relative to
    the URDF's folder; None when it is not found.

    A URDF is untrusted input, and nothing is read outside the paths it was given: a package:// path
    must stay inside the package's folder (a plain package name, no ``..`` above it, no symbolic link
    out of it); a relative or file:// path inside :func:`_own_roots`. Anything else is a RobotError
    naming the path (the caller adds the link).
    """
    if filename.startswith("package://"):
        pkg, _, rel = filename[len("package://") :].partition("/")
        normal = os.path.normpath(rel) if rel else ""
        if pkg in ("", ".", "..") or not rel or normal == ".." or normal.startswith(("../", "/")):
            raise RobotError(f"{filename!r} escapes package '{pkg}'")
        for root in _package_roots(pkg, urdf_dir):
            found = _found_inside(root / rel, root, filename)
            if found is not None:
                return found
        return None
    path = Path(filename.removeprefix("file://"))
    path = Path(os.path.normpath(path if path.is_absolute() else urdf_dir / path))
    for root in _own_roots(urdf_dir):
        if path.is_relative_to(Path(os.path.normpath(root))):
            return _found_inside(path, root, filename)
    raise RobotError(f"{filename!r} is outside the URDF's folder {urdf_dir} (and its package)")


def _mesh_file(filename: str, urdf_dir: Path, where: str, link: str) -> Path | None:
    """:func:`resolve_mesh_path`, its error naming the URDF and the link."""
    try:
        return resolve_mesh_path(filename, urdf_dir)
    except RobotError as exc:
        raise RobotError(f"{where}: link '{link}': mesh {exc}") from None


def parse_urdf(text: str, path: Path | None = None, repair: bool = False) -> UrdfModel:
    """Parse and validate URDF text; raise RobotError with one readable line on bad input.

    The element tree is sanitised in place while it is read (meshes, textures, token inertials, Gazebo
    and transmission tags removed; axes normalised; limits rewritten) and serialised as the physics
    URDF. ``repair``: replace defective inertias (:func:`_repairer`) instead of refusing them.
    """
    where = str(path) if path is not None else "URDF"
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise RobotError(f"{where}: not valid XML ({exc})") from None
    if root.tag != "robot":
        raise RobotError(f"{where}: root element is <{root.tag}>, expected <robot>")
    _check_tree(root, where)
    urdf_dir = path.parent if path is not None else Path.cwd()
    notes: list[str] = []
    meshes: dict[str, str] = {}
    floating_root = _drop_floating_root(root, where, notes)
    link_names, inertials = _parse_links(root, where, urdf_dir, notes, meshes, repair)
    joints = _parse_joints(root, where, link_names, notes)
    root_link = _find_root(link_names, joints, where)
    spheres = _collision_spheres(root, where)
    if not any(j.type in MOVABLE_JOINT_TYPES for j in joints):
        raise RobotError(f"{where}: no movable joints")
    _drop_engine_tags(root)
    physics = ET.tostring(root, encoding="unicode")
    return UrdfModel(
        root.get("name") or "robot",
        path,
        tuple(joints),
        tuple(inertials),
        root_link,
        physics,
        meshes,
        tuple(notes),
        spheres,
        floating_root,
    )


MAX_XML_DEPTH = 64
"""Elements nested deeper are refused (a URDF needs 5: robot, link, visual, geometry, mesh); Python's
XML writer recurses, so a deeper file would end in a RecursionError."""
_GEOMETRY_NUMBERS = {"box": {"size": 3}, "cylinder": {"radius": 1, "length": 1}, "sphere": {"radius": 1}}


def _check_tree(root: ET.Element, where: str) -> None:
    """Untrusted input the rest of the parser does not read, checked once: nesting depth, and the
    numbers of every <origin> and primitive shape (finite, or MuJoCo and PyBullet load NaN poses)."""
    stack = [(root, 1)]
    while stack:
        elem, depth = stack.pop()
        if depth > MAX_XML_DEPTH:
            raise RobotError(f"{where}: elements nested more than {MAX_XML_DEPTH} deep")
        stack.extend((child, depth + 1) for child in elem)
    for owner in (*root.findall("joint"), *root.findall("link")):
        what = f"{where}: {owner.tag} '{owner.get('name')}'"
        for origin in owner.iter("origin"):
            for key in ("xyz", "rpy"):
                _floats(origin.get(key), 3, 0.0, f"{what} origin {key}")
        for shape in owner.iter():
            for key, n in _GEOMETRY_NUMBERS.get(shape.tag, {}).items():
                if shape.get(key) is not None:
                    _floats(shape.get(key), n, 0.0, f"{what} {shape.tag} {key}")


def _drop_floating_root(root: ET.Element, where: str, notes: list[str]) -> bool:
    """Remove a ``floating`` joint whose parent is a massless root link (a ``world`` frame), with that
    link: the child becomes the root, floating. A floating joint anywhere else is refused."""
    links = {link.get("name"): link for link in root.findall("link")}
    children = {je.find("child").get("link") for je in root.findall("joint") if je.find("child") is not None}
    for je in root.findall("joint"):
        if je.get("type") != "floating":
            continue
        parent = je.find("parent")
        parent_name = parent.get("link") if parent is not None else None
        siblings = [
            j
            for j in root.findall("joint")
            if (j.find("parent") is not None and j.find("parent").get("link") == parent_name)
        ]
        parent_link = links.get(parent_name)
        massless = parent_link is not None and parent_link.find("inertial") is None
        if parent_name in children or not massless or len(siblings) != 1:
            raise RobotError(
                f"{where}: joint '{je.get('name')}' is floating below the root; only a floating root joint "
                "(from a massless world link) is supported"
            )
        root.remove(je)
        root.remove(parent_link)
        notes.append(f"joint '{je.get('name')}': floating root joint from '{parent_name}' read as a floating base")
        return True
    return False


def _collision_spheres(root: ET.Element, where: str) -> dict[str, tuple[tuple[float, float, float], float]]:
    """Each link's first sphere collision: (centre in the link frame, radius), both in m."""
    spheres = {}
    for link in root.findall("link"):
        for shape in link.findall("collision"):
            sphere = shape.find("geometry/sphere")
            if sphere is None:
                continue
            name = link.get("name")
            radius = _attr_float(sphere, "radius", 0.0, f"{where}: link '{name}' collision sphere")
            origin = shape.find("origin")
            centre = _floats(
                origin.get("xyz") if origin is not None else None, 3, 0.0, f"{where}: link '{name}' collision xyz"
            )
            if radius > 0:
                spheres[name] = (centre, radius)
            break
    return spheres


def _parse_links(
    root: ET.Element, where: str, urdf_dir: Path, notes: list[str], meshes: dict[str, str], repair: bool = False
) -> tuple[list[str], list[LinkInertial]]:
    """Every <link>, in document order: its name (unique) and its inertial, if it carries mass.

    Sanitises the links in place: token inertials of massless frames, mesh shapes and textures are
    removed (see :func:`_drop_meshes`), defective inertias replaced when ``repair``; each change is
    added to ``notes``.
    """
    repairer = _repairer(root, where, urdf_dir, notes) if repair else None
    link_names: list[str] = []
    inertials: list[LinkInertial] = []
    for link in root.findall("link"):
        name = link.get("name")
        if not name:
            raise RobotError(f"{where}: a <link> has no name")
        if name in link_names:
            raise RobotError(f"{where}: link '{name}' is defined twice")
        link_names.append(name)
        inertial = _parse_inertial(link, where, repairer)
        if inertial is not None:
            inertials.append(inertial)
        elif link.find("inertial") is not None:
            # A massless frame written as a (token) inertial: drop it, so that every engine sees
            # exactly the same massless link (Pinocchio's recomposed inertias skip it).
            link.remove(link.find("inertial"))
            notes.append(f"link '{name}': zero-inertia, near-zero mass inertial treated as a massless frame")
        _drop_meshes(link, name, urdf_dir, notes, meshes, where)
    _drop_textures(root, where, urdf_dir)
    if not link_names:
        raise RobotError(f"{where}: no <link> elements")
    return link_names, inertials


def _drop_meshes(
    link: ET.Element, name: str, urdf_dir: Path, notes: list[str], meshes: dict[str, str], where: str = "URDF"
) -> None:
    """Remove the link's mesh shapes (visual and collision) from the physics URDF.

    Meshes carry no physics here (inertia comes from <inertial> only, contacts are off), and an
    unresolvable ``package://`` path would stop an engine from loading the file. Those found are
    kept in ``meshes`` for rendering, under '<link>/<visual|collision>/<index among that kind>'. A
    path that escapes the URDF's folder or package is refused (:func:`resolve_mesh_path`).
    """
    dropped = 0
    for kind in ("visual", "collision"):
        for index, shape in enumerate(link.findall(kind)):
            mesh = shape.find("geometry/mesh")
            if mesh is None:
                continue
            resolved = _mesh_file(mesh.get("filename", ""), urdf_dir, where, name)
            if resolved is not None:
                meshes[f"{name}/{kind}/{index}"] = str(resolved)
            link.remove(shape)
            dropped += 1
    if dropped:
        notes.append(f"link '{name}': dropped {dropped} mesh shape(s) (no physics in fixed-base dynamics)")


def _drop_textures(root: ET.Element, where: str, urdf_dir: Path) -> None:
    """Remove every material's <texture> (they carry no physics, and PyBullet would read the file), each
    path first checked like a mesh's: a URDF that names a file outside its folder or package is refused."""
    owners = [(f"material '{m.get('name')}'", m) for m in root.findall("material")]
    owners += [(f"link '{link.get('name')}'", link) for link in root.findall("link")]
    for owner, elem in owners:
        for holder in list(elem.iter()):
            for texture in holder.findall("texture"):
                try:
                    resolve_mesh_path(texture.get("filename", ""), urdf_dir)
                except RobotError as exc:
                    raise RobotError(f"{where}: {owner}: texture {exc}") from None
                holder.remove(texture)


def _parse_joints(root: ET.Element, where: str, link_names: list[str], notes: list[str]) -> list[UrdfJoint]:
    """Every <joint>, in document order, checked to form a tree over ``link_names`` (each link the
    child of at most one joint); the root itself is found by :func:`_find_root`."""
    joints: list[UrdfJoint] = []
    names: set[str] = set()
    children: set[str] = set()
    for je in root.findall("joint"):
        joint = _parse_joint(je, where, link_names, names, children, notes)
        names.add(joint.name)
        children.add(joint.child)
        joints.append(joint)
    return _resolve_mimics(root, joints, where, notes)


def _parse_joint(
    je: ET.Element, where: str, link_names: list[str], seen: set[str], children: set[str], notes: list[str]
) -> UrdfJoint:
    """One <joint>: validated, with its axis normalised and its limits sanitised in place.

    ``seen``: the names of the joints before it; ``children``: the links that are already a child.
    """
    name = je.get("name")
    jtype = je.get("type")
    if not name:
        raise RobotError(f"{where}: a <joint> has no name")
    what = f"{where}: joint '{name}'"
    if name in seen:
        raise RobotError(f"{what} is defined twice")
    if jtype == "planar":
        raise RobotError(f"{what} is planar, which the backends cannot express alike")
    if jtype == "floating":
        raise RobotError(f"{what} is floating below the root; only a floating root joint is supported")
    if jtype not in (*MOVABLE_JOINT_TYPES, "fixed"):
        raise RobotError(f"{what} has unknown type {jtype!r}")
    mimic = _parse_mimic(je, jtype, what)
    parent_name, child_name = _joint_links(je, where, name, link_names, children)
    if jtype in MOVABLE_JOINT_TYPES:
        _normalise_axis(je, what)
    limit = je.find("limit")
    lower = _attr_float(limit, "lower", 0.0, f"{what} limit")
    upper = _attr_float(limit, "upper", 0.0, f"{what} limit")
    effort = _attr_float(limit, "effort", 0.0, f"{what} limit")
    velocity = _attr_float(limit, "velocity", 0.0, f"{what} limit")
    damping, friction = _joint_dynamics(je, what)
    if mimic is None:
        jtype, lower, upper = _joint_range(je, jtype, lower, upper, where, name, notes)
    elif lower > upper:
        raise RobotError(f"{what} has lower limit {lower:g} above upper limit {upper:g}")
    elif lower == upper:  # no limits given (the exporters' "0 0"): none to fold into the joint it follows
        lower, upper = -math.inf, math.inf
    effort_limit = effort if effort > 0 else math.inf
    return UrdfJoint(
        name,
        jtype,
        parent_name,
        child_name,
        lower,
        upper,
        effort_limit,
        velocity,
        damping,
        friction,
        mimic,
    )


def _joint_links(je: ET.Element, where: str, name: str, link_names: list[str], children: set[str]) -> tuple[str, str]:
    """The joint's (parent, child) link names: both defined, the child no other joint's child."""
    parent = je.find("parent")
    child = je.find("child")
    parent_name = parent.get("link") if parent is not None else None
    child_name = child.get("link") if child is not None else None
    for role, lname in (("parent", parent_name), ("child", child_name)):
        if lname not in link_names:
            raise RobotError(f"{where}: joint '{name}' {role} link {lname!r} is not defined")
    if child_name in children:
        raise RobotError(f"{where}: link '{child_name}' is the child of two joints")
    return parent_name, child_name


def _normalise_axis(je: ET.Element, what: str) -> None:
    """Check a movable joint's <axis xyz> and rewrite it as a unit vector (no <axis>: left as is)."""
    axis_elem = je.find("axis")
    axis = _floats(axis_elem.get("xyz") if axis_elem is not None else None, 3, 0.0, f"{what} axis")
    if axis_elem is not None:
        norm = float(np.linalg.norm(axis))
        if norm < 1e-9:
            raise RobotError(f"{what} has a zero axis")
        # PyBullet uses a non-unit axis as given (scaling the joint); MuJoCo and
        # Pinocchio normalise it. Normalise once, here.
        axis_elem.set("xyz", " ".join(repr(float(c) / norm) for c in axis))


def _joint_dynamics(je: ET.Element, what: str) -> tuple[float, float]:
    """(damping, friction) from <dynamics>, both non-negative; 0 when not given."""
    dyn = je.find("dynamics")
    damping = _attr_float(dyn, "damping", 0.0, f"{what} dynamics")
    friction = _attr_float(dyn, "friction", 0.0, f"{what} dynamics")
    if damping < 0 or friction < 0:
        raise RobotError(f"{what} has negative damping or friction")
    return damping, friction


def _joint_range(
    je: ET.Element, jtype: str, lower: float, upper: float, where: str, name: str, notes: list[str]
) -> tuple[str, float, float]:
    """(type, lower, upper) after the exporters' quirks; rewrites the joint element to match."""
    limit = je.find("limit")
    if jtype in ("revolute", "prismatic"):
        if limit is None and jtype == "revolute":
            raise RobotError(f"{where}: revolute joint '{name}' has no <limit>")
        if lower > upper:
            raise RobotError(f"{where}: joint '{name}' has lower limit {lower:g} above upper limit {upper:g}")
        if lower == upper:
            # Exporters write lower=upper (often 0 0) for "no limit given". Locking the joint
            # would silently change the robot; treat it as unlimited and say so.
            notes.append(f"joint '{name}': equal lower and upper limits ({lower:g}); treated as unlimited")
            lower, upper = -math.inf, math.inf
            if jtype == "revolute":
                # An unlimited revolute joint is a continuous joint in every engine.
                je.set("type", "continuous")
                jtype = "continuous"
    elif jtype == "continuous":
        lower, upper = -math.inf, math.inf
    if limit is not None and not math.isfinite(lower):
        # PyBullet reads lower = upper = 0 on a continuous joint as a joint locked at 0.
        limit.attrib.pop("lower", None)
        limit.attrib.pop("upper", None)
    return jtype, lower, upper


def _parse_mimic(je: ET.Element, jtype: str, what: str) -> Mimic | None:
    """The joint's ``<mimic>``, checked on its own (``_resolve_mimics`` checks the joint it names)."""
    elem = je.find("mimic")
    if elem is None:
        return None
    if jtype not in MIMIC_JOINT_TYPES:
        # Pinocchio's mimic joints need one configuration entry on both sides (a continuous joint has
        # two, cos and sin), and a fixed joint has nothing to follow with.
        raise RobotError(f"{what} is {jtype} and uses <mimic>; only revolute and prismatic joints can mimic")
    ref = elem.get("joint")
    if not ref:
        raise RobotError(f"{what} has a <mimic> without joint=...")
    multiplier = _attr_float(elem, "multiplier", 1.0, f"{what} mimic")
    offset = _attr_float(elem, "offset", 0.0, f"{what} mimic")
    if multiplier == 0.0:
        raise RobotError(f"{what} mimics with multiplier 0 (held at its offset): make it a fixed joint")
    return Mimic(ref, multiplier, offset)


def _resolve_mimics(root: ET.Element, joints: list[UrdfJoint], where: str, notes: list[str]) -> list[UrdfJoint]:
    """Check each mimic joint against the joint it follows, and fold its limits, damping and friction
    into that joint, in the tree too.

    Why fold: a mimic joint is a derived coordinate, q = multiplier * q_ref + offset, so in reduced
    coordinates its limits are limits of q_ref (intersected with q_ref's own), its viscous damping D adds
    multiplier^2 D to q_ref's and its Coulomb friction F adds |multiplier| F (the same power dissipated).
    Every engine then has one limit, one damper and one friction level on the coordinate, none on the
    mimic (MuJoCo's and PyBullet's copies of it would otherwise hold redundant limits against their
    coupling constraint, and PyBullet's damping and friction, applied per coordinate, would miss it).
    Re-parsing the rewritten tree changes nothing (the mimic has nothing left to fold).
    """
    by_name = {j.name: j for j in joints}
    elements = {je.get("name"): je for je in root.findall("joint")}
    for j in joints:
        if j.mimic is None:
            continue
        what = f"{where}: joint '{j.name}'"
        ref = by_name.get(j.mimic.joint)
        if ref is None:
            raise RobotError(f"{what} mimics '{j.mimic.joint}', which is not a joint of this URDF")
        if ref.name == j.name:
            raise RobotError(f"{what} mimics itself")
        if ref.mimic is not None:
            raise RobotError(
                f"{what} mimics '{ref.name}', itself a mimic of '{ref.mimic.joint}': mimic chains are not "
                f"supported (mimic '{ref.mimic.joint}' directly)"
            )
        if ref.type not in MIMIC_JOINT_TYPES:
            raise RobotError(f"{what} mimics '{ref.name}', a {ref.type} joint; only revolute and prismatic ones can be")
        m, c = j.mimic.multiplier, j.mimic.offset
        lo, hi = sorted(((j.lower - c) / m, (j.upper - c) / m))
        lower, upper = max(ref.lower, lo), min(ref.upper, hi)
        if lower > upper:
            raise RobotError(f"{what}: its limits leave '{ref.name}' (which it mimics) no position to take")
        folded = replace(
            ref,
            lower=lower,
            upper=upper,
            damping=ref.damping + m * m * j.damping,
            friction=ref.friction + abs(m) * j.friction,
        )
        if folded != ref:
            _write_range_and_dynamics(elements[ref.name], folded)
            notes.append(f"joint '{j.name}': mimics '{ref.name}'; its limits, damping and friction act on '{ref.name}'")
        by_name[ref.name] = folded
        by_name[j.name] = replace(j, lower=-math.inf, upper=math.inf, damping=0.0, friction=0.0)
        _strip_mimic(elements[j.name])
    return [by_name[j.name] for j in joints]


def _write_range_and_dynamics(je: ET.Element, joint: UrdfJoint) -> None:
    """Rewrite a joint element's limits and <dynamics> to ``joint``'s (both limits finite, or neither)."""
    limit = je.find("limit")
    if limit is None:
        limit = ET.SubElement(je, "limit", effort="0", velocity="0")
    if math.isfinite(joint.lower):
        limit.set("lower", repr(joint.lower))
        limit.set("upper", repr(joint.upper))
    dyn = je.find("dynamics")
    if dyn is None:
        dyn = ET.SubElement(je, "dynamics")
    dyn.set("damping", repr(joint.damping))
    dyn.set("friction", repr(joint.friction))


def _strip_mimic(je: ET.Element) -> None:
    """A mimic joint's element without limits or <dynamics> (folded into the joint it follows). Its
    <limit> element stays, without lower and upper: a revolute joint needs one (URDF), and PyBullet reads
    a missing pair as lower 0 > upper -1, i.e. no limit; MuJoCo's and Pinocchio's are turned off in
    ``mjcf.py`` and by Pinocchio's mimic joint itself."""
    limit = je.find("limit")
    if limit is None:
        limit = ET.SubElement(je, "limit", effort="0", velocity="0")
    limit.attrib.pop("lower", None)
    limit.attrib.pop("upper", None)
    for dyn in je.findall("dynamics"):
        je.remove(dyn)


def _find_root(link_names: list[str], joints: list[UrdfJoint], where: str) -> str:
    """The one link that is no joint's child: a fixed-base robot is a single tree."""
    children = {j.child for j in joints}
    roots = [n for n in link_names if n not in children]
    if len(roots) != 1:
        raise RobotError(f"{where}: expected one root link, found {len(roots)}: {', '.join(roots[:5])}")
    return roots[0]


def _drop_engine_tags(root: ET.Element) -> None:
    """Remove <gazebo> and <transmission>: simulator- and ROS-specific, read by no backend alike."""
    for tag in ("gazebo", "transmission"):
        for elem in root.findall(tag):
            root.remove(elem)


def load_urdf(path: str | Path, repair: bool = False) -> UrdfModel:
    """The URDF file at ``path``, parsed (:func:`parse_urdf`); one RobotError line for anything wrong."""
    path = Path(path)
    try:
        if path.stat().st_size > MAX_URDF_BYTES:
            raise RobotError(f"{path}: {path.stat().st_size / 2**20:.0f} MiB is too large for a URDF")
        text = path.read_text()
    except FileNotFoundError:
        raise RobotError(f"{path}: no such URDF file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise RobotError(f"{path}: cannot read URDF ({exc})") from None
    return parse_urdf(text, path.resolve(), repair)


def floating_at(model: UrdfModel, feet: tuple[str, ...]) -> UrdfModel:
    """The physics description of a floating-base robot: rooted at its first massive link (the
    massless frames above it, such as Unitree's dummy ``base``, removed), with the feet's sphere
    collisions as its only collision geometry.

    Why re-root: the free joint must sit on a body that carries mass (MuJoCo refuses a free joint
    on a massless body, and a massless chain above it only shifts where the base frame is); the
    base frame is then the first massive link's frame in every engine. Why feet only: a legged robot
    is meant to touch the ground with its feet; contacts of the trunk, hips or thighs would be
    engine-specific primitive-pair collisions (18 boxes and 16 cylinders on the Go1) that no
    conformance check compares; termination on them is the task's business, by kinematics.
    """
    root = ET.fromstring(model.physics_urdf)
    massive = {li.name for li in model.inertials}
    base = model.root_link
    while base not in massive:
        below = [j for j in model.joints if j.parent == base]
        if len(below) != 1 or below[0].type != "fixed":
            raise RobotError(
                f"{model.path or model.name}: the massless root '{base}' of a floating-base robot must carry one "
                "fixed joint to the base link"
            )
        joint = next(je for je in root.findall("joint") if je.get("name") == below[0].name)
        origin = joint.find("origin")
        xyz = _floats(origin.get("xyz") if origin is not None else None, 3, 0.0, "origin")
        rpy = _floats(origin.get("rpy") if origin is not None else None, 3, 0.0, "origin")
        if any(xyz) or any(rpy):
            raise RobotError(
                f"{model.path or model.name}: joint '{below[0].name}' above the floating base has an offset origin; "
                "the base frame must be the first massive link's frame"
            )
        root.remove(joint)
        root.remove(next(li for li in root.findall("link") if li.get("name") == base))
        base = below[0].child
    for link in root.findall("link"):
        for shape in link.findall("collision"):
            if link.get("name") not in feet or shape.find("geometry/sphere") is None:
                link.remove(shape)
    text = ET.tostring(root, encoding="unicode")
    parsed = parse_urdf(text, model.path)
    return replace(
        parsed,
        name=model.name,
        meshes=model.meshes,
        notes=(*model.notes, f"floating base at link '{base}'; collisions: the feet's spheres only"),
        collision_spheres={k: v for k, v in model.collision_spheres.items() if k in feet},
        floating_root=True,
    )


def lock_joints(model: UrdfModel, values: dict, where: str) -> UrdfModel:
    """The physics description with the joints of ``values`` (name -> position, rad or m) frozen there.

    Each becomes a fixed joint whose origin is its origin composed with its motion at that position
    (a rotation about its axis, or a translation along it), so every backend loads the same single
    transformation and the joint cannot move in any of them: locking is exact by construction. The
    mimics of a locked joint are locked with it (at multiplier * value + offset); naming a mimic joint
    itself is refused (lock the joint it follows). A position outside the joint's limits, an unknown
    or fixed joint, or a value that is not a finite number is one RobotError line.
    """
    if not isinstance(values, dict):
        raise RobotError(f"{where}: [locked_joints] must be a table of joint = position (rad or m)")
    if not values:
        return model
    frozen = _locked_positions(model, values, where)
    root = ET.fromstring(model.physics_urdf)
    for je in root.findall("joint"):
        if je.get("name") in frozen:
            _freeze(je, frozen[je.get("name")])
    parsed = parse_urdf(ET.tostring(root, encoding="unicode"), model.path)
    notes = [f"joint '{n}': locked at {v:g} (a fixed joint, its position in the origin)" for n, v in frozen.items()]
    return replace(
        parsed,
        name=model.name,
        meshes=model.meshes,
        notes=(*model.notes, *notes),
        floating_root=model.floating_root,
    )


def _locked_positions(model: UrdfModel, values: dict, where: str) -> dict[str, float]:
    """Joint name -> locked position, checked, the mimics of a locked joint included."""
    joints = {j.name: j for j in model.joints}
    frozen: dict[str, float] = {}
    for name, value in values.items():
        joint = joints.get(name)
        if joint is None:
            raise RobotError(f"{where}: locked_joints names unknown joint '{name}'")
        if joint.type == "fixed":
            raise RobotError(f"{where}: locked_joints.{name}: '{name}' is a fixed joint already")
        if joint.mimic is not None:
            raise RobotError(
                f"{where}: locked_joints.{name}: '{name}' mimics '{joint.mimic.joint}'; lock '{joint.mimic.joint}' "
                "(its mimics follow)"
            )
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise RobotError(f"{where}: locked_joints.{name} must be a finite number (rad or m), got {value!r}")
        if not joint.lower <= value <= joint.upper:
            raise RobotError(
                f"{where}: locked_joints.{name} = {value:g} is outside the joint limits [{joint.lower:g}, {joint.upper:g}]"
            )
        frozen[name] = float(value)
        for follower in model.mimic_joints:
            if follower.mimic.joint == name:
                frozen[follower.name] = follower.mimic.multiplier * float(value) + follower.mimic.offset
    return frozen


def _freeze(je: ET.Element, position: float) -> None:
    """Rewrite a movable joint element as a fixed joint at ``position`` (rad or m)."""
    origin = je.find("origin")
    xyz = np.array(_floats(origin.get("xyz") if origin is not None else None, 3, 0.0, "origin xyz"))
    rpy = _floats(origin.get("rpy") if origin is not None else None, 3, 0.0, "origin rpy")
    axis_elem = je.find("axis")
    axis = np.array(_floats(axis_elem.get("xyz"), 3, 0.0, "axis") if axis_elem is not None else (1.0, 0.0, 0.0))
    rotation = rpy_to_matrix(rpy)
    if je.get("type") == "prismatic":
        xyz = xyz + rotation @ (axis * position)
    else:
        rotation = rotation @ axis_angle_matrices(axis, np.array([position]))[0]
    for elem in list(je):
        if elem.tag not in ("parent", "child", "origin"):
            je.remove(elem)
    if origin is None:
        origin = ET.SubElement(je, "origin")
    origin.set("xyz", " ".join(repr(float(v)) for v in xyz))
    origin.set("rpy", " ".join(repr(float(v)) for v in _matrix_to_rpy(rotation)))
    je.set("type", "fixed")


def _matrix_to_rpy(rotation: np.ndarray) -> tuple[float, float, float]:
    """URDF roll-pitch-yaw of a rotation matrix (the inverse of ``rpy_to_matrix``; at pitch +-pi/2,
    where roll and yaw share one axis, all of it is put in roll)."""
    pitch = math.asin(max(-1.0, min(1.0, -float(rotation[2, 0]))))
    if abs(rotation[2, 0]) < 1.0 - 1e-12:
        roll = math.atan2(rotation[2, 1], rotation[2, 2])
        yaw = math.atan2(rotation[1, 0], rotation[0, 0])
    else:
        roll, yaw = math.atan2(-rotation[1, 2], rotation[1, 1]), 0.0
    return roll, pitch, yaw
