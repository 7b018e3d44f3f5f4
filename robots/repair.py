"""Replacement inertias for the defective ``<inertial>`` tags of third-party URDFs (``--repair``).

Exporters and hand-written URDFs often give a massive link a zero inertia (Baxter's gripper tips), or
one that no rigid body has: not positive definite, or principal moments that break the triangle
inequality (the Allegro hand's fingertips). Every engine refuses or silently alters such a body, each
differently, so by default the URDF is refused; with repair on, the defective inertia is replaced by
that of a uniform solid of the link's own mass, sized from the link's collision geometry:

1. the axis-aligned bounding box, in the link frame, of its collision shapes (box, cylinder, sphere
   primitives, and STL or OBJ meshes, which are read for their vertices) -> a solid box of those
   extents; a link whose only collision shape is a sphere -> that solid sphere;
2. no usable collision geometry (none, only COLLADA/other meshes, or a degenerate box) -> a solid
   sphere whose radius is half the longest offset of the link's child joints, or
   ``FALLBACK_RADIUS_M`` for a leaf link.

The mass and the centre of mass are the URDF's; the solid is centred on that COM, its axes the link
frame's. The replacement is an estimate: its only claim is to be a realisable inertia of the right
mass and size, identical in every backend, with a note saying what was changed.
"""

from __future__ import annotations

import math
import re
import xml.etree.ElementTree as ET
from collections.abc import Callable
from pathlib import Path

import numpy as np

from robots.geometry import parse_numbers, rpy_to_matrix

FALLBACK_RADIUS_M = 0.05
"""Sphere radius for a link with no usable collision geometry and no child joint (a hand-sized tip)."""
MAX_MESH_BYTES = 64 * 2**20
"""Meshes larger than this are not read for their bounding box (the fallback applies)."""

_ASCII_VERTEX = re.compile(rb"^\s*vertex\s+(\S+)\s+(\S+)\s+(\S+)", re.MULTILINE)
_OBJ_VERTEX = re.compile(rb"^v\s+(\S+)\s+(\S+)\s+(\S+)", re.MULTILINE)


def inertia_defect(inertia: np.ndarray) -> str | None:
    """Why a 3x3 inertia about the COM is no rigid body's, in words; None when it is one.

    Realisable: positive definite, and the principal moments obey the triangle inequality (to a
    relative 1e-9, so that a flat plate's a + b = c passes).
    """
    eig = np.linalg.eigvalsh(inertia)
    moments = np.array2string(eig, precision=4)
    if eig[0] <= 0.0:
        return f"inertia is not positive definite (principal moments {moments})"
    a, b, c = eig
    if a + b < c - 1e-9 * c:
        return f"inertia violates the triangle inequality (principal moments {moments}: {a:.4g} + {b:.4g} < {c:.4g})"
    return None


def solid_box(mass_kg: float, size_m: np.ndarray) -> np.ndarray:
    """Inertia of a uniform solid box about its centre, along its edges."""
    x2, y2, z2 = np.asarray(size_m, dtype=float) ** 2
    return mass_kg / 12.0 * np.diag([y2 + z2, x2 + z2, x2 + y2])


def solid_sphere(mass_kg: float, radius_m: float) -> np.ndarray:
    """Inertia of a uniform solid sphere about its centre."""
    return 0.4 * mass_kg * radius_m**2 * np.eye(3)


def replacement_inertia(
    link: ET.Element,
    mass_kg: float,
    child_offsets_m: list[tuple[float, ...]],
    mesh_path: Callable[[str], Path | None],
) -> tuple[np.ndarray, str]:
    """(inertia about the COM in link axes, what it is in words) for a link whose inertia is defective.

    ``child_offsets_m``: the origin xyz of each joint whose parent is this link; ``mesh_path`` resolves
    a mesh filename (it raises for a path that escapes the URDF's folder or package). See the module
    docstring for the rules.
    """
    shapes, skipped = _collision_extents(link, mesh_path)
    if len(shapes) == 1 and shapes[0][0] == "sphere":
        radius = shapes[0][1]
        return solid_sphere(mass_kg, radius), f"solid sphere r = {radius:.4g} m (its collision sphere)"
    if shapes:
        corners = np.vstack([c for _, _, c in shapes])
        size = corners.max(axis=0) - corners.min(axis=0)
        inertia = solid_box(mass_kg, size)
        if inertia_defect(inertia) is None:
            kinds = ", ".join(sorted({kind for kind, _, _ in shapes}))
            dims = " x ".join(f"{s:.4g}" for s in size)
            return inertia, f"solid box {dims} m (bounding box of its collision {kinds})"
    lengths = [float(np.linalg.norm(o)) for o in child_offsets_m]
    why = "no usable collision geometry" + (f"; unread: {', '.join(skipped)}" if skipped else "")
    if lengths and max(lengths) > 0:
        radius = 0.5 * max(lengths)
        return solid_sphere(mass_kg, radius), f"solid sphere r = {radius:.4g} m (half its longest child offset; {why})"
    radius = FALLBACK_RADIUS_M
    return solid_sphere(mass_kg, radius), f"solid sphere r = {radius:.4g} m (default for a leaf link; {why})"


def _collision_extents(
    link: ET.Element, mesh_path: Callable[[str], Path | None]
) -> tuple[list[tuple[str, float, np.ndarray]], list[str]]:
    """Per usable collision shape: (kind, radius for a sphere else 0, its bounding-box corners in the
    link frame); and the mesh files that could not be read."""
    shapes: list[tuple[str, float, np.ndarray]] = []
    skipped: list[str] = []
    for collision in link.findall("collision"):
        geometry = collision.find("geometry")
        shape = geometry[0] if geometry is not None and len(geometry) else None
        if shape is None:
            continue
        local = _local_box(shape, mesh_path, skipped)
        if local is None:
            continue
        lo, hi = local
        corners = np.array([[(lo, hi)[i >> k & 1][k] for k in range(3)] for i in range(8)])
        origin = collision.find("origin")
        xyz = _numbers(origin.get("xyz") if origin is not None else None, 3)
        rpy = _numbers(origin.get("rpy") if origin is not None else None, 3)
        if xyz is None or rpy is None:
            continue
        world = corners @ rpy_to_matrix(tuple(rpy)).T + xyz
        radius = float(hi[0]) if shape.tag == "sphere" else 0.0
        shapes.append((shape.tag, radius, world))
    return shapes, skipped


def _local_box(shape: ET.Element, mesh_path: Callable[[str], Path | None], skipped: list[str]):
    """(lower, upper) corners of one shape's bounding box in its own frame; None when unknown."""
    if shape.tag == "box":
        size = _numbers(shape.get("size"), 3)
        return None if size is None or min(size) < 0 else (-size / 2, size / 2)
    if shape.tag in ("cylinder", "sphere"):
        radius = _numbers(shape.get("radius"), 1)
        length = _numbers(shape.get("length"), 1) if shape.tag == "cylinder" else radius * 2
        if radius is None or length is None or radius[0] <= 0 or length[0] < 0:
            return None
        half = np.array([radius[0], radius[0], length[0] / 2])
        return -half, half
    if shape.tag == "mesh":
        filename = shape.get("filename", "")
        path = mesh_path(filename)
        scale = _numbers(shape.get("scale"), 3) if shape.get("scale") is not None else np.ones(3)
        vertices = mesh_vertices(path) if path is not None else None
        if vertices is None or scale is None:
            skipped.append(Path(filename).name or filename)
            return None
        scaled = vertices * scale
        return scaled.min(axis=0), scaled.max(axis=0)
    return None


def mesh_vertices(path: Path) -> np.ndarray | None:
    """The vertices of a binary or ASCII STL, or an OBJ file, shape (n, 3), in the file's units;
    None for another format, a file over MAX_MESH_BYTES, or one that cannot be read as such."""
    suffix = path.suffix.lower()
    if suffix not in (".stl", ".obj"):
        return None
    try:
        if path.stat().st_size > MAX_MESH_BYTES:
            return None
        data = path.read_bytes()
    except OSError:
        return None
    if suffix == ".stl" and len(data) >= 84:
        count = int.from_bytes(data[80:84], "little")
        if len(data) == 84 + 50 * count and count > 0:
            record = np.dtype([("normal", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")])
            vertices = np.frombuffer(data, dtype=record, count=count, offset=84)["v"].reshape(-1, 3)
            return _finite(vertices.astype(float))
    pattern = _ASCII_VERTEX if suffix == ".stl" else _OBJ_VERTEX
    try:
        vertices = np.array([[float(v) for v in m] for m in pattern.findall(data)], dtype=float)
    except ValueError:
        return None
    return _finite(vertices.reshape(-1, 3))


def _finite(vertices: np.ndarray) -> np.ndarray | None:
    return vertices if len(vertices) and np.all(np.isfinite(vertices)) else None


def _numbers(text: str | None, n: int) -> np.ndarray | None:
    """``n`` finite numbers from a URDF attribute (zeros when absent); None when malformed."""
    if text is None:
        return np.zeros(n)
    try:
        values = parse_numbers(text)
    except ValueError:
        return None
    if len(values) != n or not all(math.isfinite(v) for v in values):
        return None
    return np.array(values)
