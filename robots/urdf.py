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
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from robots.geometry import MOVABLE_JOINT_TYPES, parse_numbers, rpy_to_matrix

MASSLESS_KG = 1e-6
"""At or below this, a link whose inertia entries are no larger is a massless frame (exporters write
0 or 1e-9; Unitree's dummy ``base`` link writes 1e-6 for the mass and every inertia entry)."""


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
        return tuple(j for j in self.joints if j.type in MOVABLE_JOINT_TYPES)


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


def _parse_inertial(link: ET.Element, where: str) -> LinkInertial | None:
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
    xyz = _floats(
        origin.get("xyz") if origin is not None else None,
        3,
        0.0,
        f"{where}: link '{name}' inertial xyz",
    )
    rpy = _floats(
        origin.get("rpy") if origin is not None else None,
        3,
        0.0,
        f"{where}: link '{name}' inertial rpy",
    )
    inertia = np.array(
        [
            [comp["ixx"], comp["ixy"], comp["ixz"]],
            [comp["ixy"], comp["iyy"], comp["iyz"]],
            [comp["ixz"], comp["iyz"], comp["izz"]],
        ]
    )
    _check_inertia(inertia, f"{where}: link '{name}'")
    rot = rpy_to_matrix(rpy)
    inertia_link_axes = rot @ inertia @ rot.T
    return LinkInertial(
        name,
        mass,
        xyz,
        tuple(tuple(float(v) for v in row) for row in inertia_link_axes),
    )


def _check_inertia(inertia: np.ndarray, what: str) -> None:
    """Physically realisable: positive definite and principal moments obey the triangle inequality."""
    eig = np.linalg.eigvalsh(inertia)
    if eig[0] <= 0.0:
        raise RobotError(
            f"{what}: inertia is not positive definite (principal moments {np.array2string(eig, precision=4)})"
        )
    a, b, c = eig
    tol = 1e-9 * c
    if a + b < c - tol:
        raise RobotError(
            f"{what}: inertia violates the triangle inequality (principal moments {np.array2string(eig, precision=4)}: "
            f"{a:.4g} + {b:.4g} < {c:.4g})"
        )


def _package_roots(urdf_dir: Path) -> list[Path]:
    roots = [Path(p) for p in os.environ.get("ROS_PACKAGE_PATH", "").split(os.pathsep) if p]
    roots += [urdf_dir, *urdf_dir.parents]
    # The example-robot-data wheel (a dependency) installs its packages under cmeel.prefix/share,
    # where the shipped Go1's package://example-robot-data/... visual meshes live.
    roots += [Path(p) / "cmeel.prefix" / "share" for p in sys.path if p.endswith("site-packages")]
    return roots


def resolve_mesh_path(filename: str, urdf_dir: Path) -> Path | None:
    """Resolve package://pkg/rel, file://abs or a relative path; None when not found."""
    if filename.startswith("package://"):
        pkg, _, rel = filename[len("package://") :].partition("/")
        for root in _package_roots(urdf_dir):
            for candidate in (
                root / pkg / rel,
                root / rel if root.name == pkg else None,
            ):
                if candidate is not None and candidate.is_file():
                    return candidate.resolve()
        return None
    if filename.startswith("file://"):
        path = Path(filename[len("file://") :])
    else:
        path = Path(filename)
        if not path.is_absolute():
            path = urdf_dir / path
    return path.resolve() if path.is_file() else None


def parse_urdf(text: str, path: Path | None = None) -> UrdfModel:
    """Parse and validate URDF text; raise RobotError with one readable line on bad input.

    The element tree is sanitised in place while it is read (meshes, token inertials, Gazebo and
    transmission tags removed; axes normalised; limits rewritten) and serialised as the physics URDF.
    """
    where = str(path) if path is not None else "URDF"
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise RobotError(f"{where}: not valid XML ({exc})") from None
    if root.tag != "robot":
        raise RobotError(f"{where}: root element is <{root.tag}>, expected <robot>")
    urdf_dir = path.parent if path is not None else Path.cwd()
    notes: list[str] = []
    meshes: dict[str, str] = {}
    floating_root = _drop_floating_root(root, where, notes)
    link_names, inertials = _parse_links(root, where, urdf_dir, notes, meshes)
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
    root: ET.Element, where: str, urdf_dir: Path, notes: list[str], meshes: dict[str, str]
) -> tuple[list[str], list[LinkInertial]]:
    """Every <link>, in document order: its name (unique) and its inertial, if it carries mass.

    Sanitises the links in place: token inertials of massless frames and mesh shapes are removed
    (see :func:`_drop_meshes`); each change is added to ``notes``.
    """
    link_names: list[str] = []
    inertials: list[LinkInertial] = []
    for link in root.findall("link"):
        name = link.get("name")
        if not name:
            raise RobotError(f"{where}: a <link> has no name")
        if name in link_names:
            raise RobotError(f"{where}: link '{name}' is defined twice")
        link_names.append(name)
        inertial = _parse_inertial(link, where)
        if inertial is not None:
            inertials.append(inertial)
        elif link.find("inertial") is not None:
            # A massless frame written as a (token) inertial: drop it, so that every engine sees
            # exactly the same massless link (Pinocchio's recomposed inertias skip it).
            link.remove(link.find("inertial"))
            notes.append(f"link '{name}': zero-inertia, near-zero mass inertial treated as a massless frame")
        _drop_meshes(link, name, urdf_dir, notes, meshes)
    if not link_names:
        raise RobotError(f"{where}: no <link> elements")
    return link_names, inertials


def _drop_meshes(link: ET.Element, name: str, urdf_dir: Path, notes: list[str], meshes: dict[str, str]) -> None:
    """Remove the link's mesh shapes (visual and collision) from the physics URDF.

    Meshes carry no physics here (inertia comes from <inertial> only, contacts are off), and an
    unresolvable ``package://`` path would stop an engine from loading the file. Those found are
    kept in ``meshes`` for rendering, under '<link>/<visual|collision>/<index among that kind>'.
    """
    dropped = 0
    for kind in ("visual", "collision"):
        for index, shape in enumerate(link.findall(kind)):
            mesh = shape.find("geometry/mesh")
            if mesh is None:
                continue
            resolved = resolve_mesh_path(mesh.get("filename", ""), urdf_dir)
            if resolved is not None:
                meshes[f"{name}/{kind}/{index}"] = str(resolved)
            link.remove(shape)
            dropped += 1
    if dropped:
        notes.append(f"link '{name}': dropped {dropped} mesh shape(s) (no physics in fixed-base dynamics)")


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
    return joints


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
    if je.find("mimic") is not None:
        raise RobotError(f"{what} uses <mimic>, which the backends cannot express alike")
    parent_name, child_name = _joint_links(je, where, name, link_names, children)
    if jtype in MOVABLE_JOINT_TYPES:
        _normalise_axis(je, what)
    limit = je.find("limit")
    lower = _attr_float(limit, "lower", 0.0, f"{what} limit")
    upper = _attr_float(limit, "upper", 0.0, f"{what} limit")
    effort = _attr_float(limit, "effort", 0.0, f"{what} limit")
    velocity = _attr_float(limit, "velocity", 0.0, f"{what} limit")
    damping, friction = _joint_dynamics(je, what)
    jtype, lower, upper = _joint_range(je, jtype, lower, upper, where, name, notes)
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


def load_urdf(path: str | Path) -> UrdfModel:
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise RobotError(f"{path}: no such URDF file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise RobotError(f"{path}: cannot read URDF ({exc})") from None
    return parse_urdf(text, path.resolve())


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
