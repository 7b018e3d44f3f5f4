"""Visual meshes for the recording: COLLADA (``.dae``) files read into triangles and thinned to a budget.

Why not hand the ``.dae`` to Rerun's URDF loader: it embeds each mesh file whole in every robot copy,
and the Go1's trunk alone is a 28.8 MB file (351k triangles): a Go1 copy weighs 33 MB in a ``.rrd``,
the report's 7 domains x 3 episodes 0.7 GB. Thinned here to :data:`MAX_TRIANGLES` per file by vertex
clustering, the same copy weighs about 1 MB and still reads as a Go1.

Only what robot meshes use is read: ``<triangles>``, ``<polylist>`` and ``<polygons>`` (fans), node
``<matrix>``/``<translate>``/``<rotate>``/``<scale>`` transforms and ``<unit meter>``. ``<up_axis>`` is
ignored, as ROS's viewers do: exporters such as MeshLab write Y_UP over geometry that is already in the
URDF link frame (the Go1's trunk.dae). Numpy only: no simulator, no mesh library.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

MAX_TRIANGLES = 3000
"""Per mesh file, after thinning (the Go1: 21 COLLADA visuals, ~45k triangles, ~1 MB per copy)."""


class MeshError(ValueError):
    """A mesh file that cannot be read; the message names the file."""


@dataclass(frozen=True)
class TriangleMesh:
    vertices: np.ndarray
    """(V, 3) float32, in the file's frame, m."""
    triangles: np.ndarray
    """(T, 3) uint32 vertex indices, counter-clockwise seen from outside."""

    def transformed(self, rotation: np.ndarray, translation: np.ndarray, scale: np.ndarray) -> TriangleMesh:
        """The mesh scaled in its own frame, then rotated and moved (a URDF visual's origin and scale)."""
        vertices = (self.vertices * scale) @ rotation.T + translation
        triangles = self.triangles if np.prod(scale) > 0 else self.triangles[:, ::-1]  # a mirror flips winding
        return TriangleMesh(vertices.astype(np.float32), triangles)

    def normals(self) -> np.ndarray:
        """(V, 3) unit vertex normals, area-weighted over the adjacent triangles (Rerun shades with them)."""
        v = self.vertices.astype(np.float64)
        t = self.triangles.astype(np.int64)
        face = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
        normals = np.zeros_like(v)
        for k in range(3):
            np.add.at(normals, t[:, k], face)
        length = np.linalg.norm(normals, axis=1, keepdims=True)
        return (normals / np.where(length > 0, length, 1.0)).astype(np.float32)


def _local(tag: str) -> str:
    return tag.rsplit("}", 1)[-1]


def _children(element: ET.Element, name: str) -> list[ET.Element]:
    return [child for child in element if _local(child.tag) == name]


def _floats(element: ET.Element | None) -> np.ndarray:
    return np.array((element.text or "").split(), dtype=np.float64) if element is not None else np.zeros(0)


def _sources(mesh: ET.Element) -> dict[str, np.ndarray]:
    """Per source id (and per <vertices> id, which names its POSITION source): (n, stride) values."""
    out = {}
    for source in _children(mesh, "source"):
        values = _floats(next((c for c in source if _local(c.tag) == "float_array"), None))
        accessor = next((a for a in source.iter() if _local(a.tag) == "accessor"), None)
        stride = int(accessor.get("stride", 3)) if accessor is not None else 3
        out[source.get("id")] = values[: len(values) // stride * stride].reshape(-1, stride)
    for vertices in _children(mesh, "vertices"):
        for inp in _children(vertices, "input"):
            if inp.get("semantic") == "POSITION":
                out[vertices.get("id")] = out[inp.get("source", "").lstrip("#")]
    return out


def _primitive_triangles(primitive: ET.Element, sources: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """One <triangles>/<polylist>/<polygons> element: its positions and (T, 3) indices into them."""
    inputs = _children(primitive, "input")
    stride = 1 + max((int(i.get("offset", 0)) for i in inputs), default=0)
    vertex = next((i for i in inputs if i.get("semantic") == "VERTEX"), None)
    if vertex is None:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    positions = sources[vertex.get("source", "").lstrip("#")][:, :3]
    offset = int(vertex.get("offset", 0))
    kind = _local(primitive.tag)
    polygons = [_floats(p).astype(np.int64) for p in _children(primitive, "p")]
    if kind == "triangles":
        corners = np.concatenate(polygons).reshape(-1, stride)[:, offset].reshape(-1, 3)
        return positions, corners
    if kind == "polylist":
        counts = _floats(next(iter(_children(primitive, "vcount")), None)).astype(np.int64)
        flat = np.concatenate(polygons).reshape(-1, stride)[:, offset]
        polygons = np.split(flat, np.cumsum(counts)[:-1])
    else:  # <polygons>: one <p> per polygon
        polygons = [p.reshape(-1, stride)[:, offset] for p in polygons]
    fans = [np.stack([np.full(len(p) - 2, p[0]), p[1:-1], p[2:]], axis=1) for p in polygons if len(p) >= 3]
    return positions, np.concatenate(fans) if fans else np.zeros((0, 3), dtype=np.int64)


def _geometry(geometry: ET.Element) -> TriangleMesh:
    parts_v, parts_t, count = [], [], 0
    for mesh in _children(geometry, "mesh"):
        sources = _sources(mesh)
        for primitive in mesh:
            if _local(primitive.tag) in ("triangles", "polylist", "polygons"):
                positions, triangles = _primitive_triangles(primitive, sources)
                parts_v.append(positions)
                parts_t.append(triangles + count)
                count += len(positions)
    if not parts_v:
        return TriangleMesh(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint32))
    return TriangleMesh(np.concatenate(parts_v).astype(np.float32), np.concatenate(parts_t).astype(np.uint32))


def _node_matrix(node: ET.Element) -> np.ndarray:
    """A node's local transform: its matrix/translate/rotate/scale children composed in order."""
    out = np.eye(4)
    for child in node:
        name, values, step = _local(child.tag), _floats(child), np.eye(4)
        if name == "matrix" and values.size == 16:
            step = values.reshape(4, 4)
        elif name == "translate" and values.size == 3:
            step[:3, 3] = values
        elif name == "scale" and values.size == 3:
            step[:3, :3] = np.diag(values)
        elif name == "rotate" and values.size == 4:
            axis = values[:3] / (np.linalg.norm(values[:3]) or 1.0)
            k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
            angle = np.radians(values[3])
            step[:3, :3] = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k
        else:
            continue
        out = out @ step
    return out


def _instances(node: ET.Element, parent: np.ndarray, out: list[tuple[str, np.ndarray]]) -> None:
    world = parent @ _node_matrix(node)
    for child in node:
        if _local(child.tag) == "instance_geometry":
            out.append((child.get("url", "").lstrip("#"), world))
        elif _local(child.tag) == "node":
            _instances(child, world, out)


def read_collada(path: Path) -> TriangleMesh:
    """Every geometry the file's visual scene instantiates, in the file's frame in metres, as one mesh
    (every geometry of the library when there is no scene). MeshError naming the file when unreadable."""
    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError) as exc:
        raise MeshError(f"{path}: not a readable COLLADA file ({exc})") from None
    unit = next((e for e in root.iter() if _local(e.tag) == "unit"), None)
    meter = float(unit.get("meter", 1.0)) if unit is not None else 1.0
    geometries = {g.get("id"): g for g in root.iter() if _local(g.tag) == "geometry"}
    instances: list[tuple[str, np.ndarray]] = []
    for scene in (e for e in root.iter() if _local(e.tag) == "visual_scene"):
        for node in _children(scene, "node"):
            _instances(node, np.eye(4), instances)
    if not instances:
        instances = [(gid, np.eye(4)) for gid in geometries]
    parts_v, parts_t, count = [], [], 0
    for gid, matrix in instances:
        if gid not in geometries:
            continue
        mesh = _geometry(geometries[gid])
        parts_v.append(mesh.vertices @ matrix[:3, :3].T + matrix[:3, 3])
        parts_t.append(mesh.triangles.astype(np.int64) + count)
        count += len(mesh.vertices)
    if not count:
        raise MeshError(f"{path}: no triangles in the COLLADA file")
    vertices = (np.concatenate(parts_v) * meter).astype(np.float32)
    return TriangleMesh(vertices, np.concatenate(parts_t).astype(np.uint32))


def _cluster(mesh: TriangleMesh, cell_m: float) -> TriangleMesh:
    """Vertex clustering: vertices in one grid cell merge at their mean; collapsed triangles go."""
    v = mesh.vertices.astype(np.float64)
    keys = np.floor((v - v.min(axis=0)) / cell_m).astype(np.int64)
    _, cluster, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    cluster = cluster.reshape(-1)
    merged = np.zeros((len(counts), 3))
    np.add.at(merged, cluster, v)
    merged /= counts[:, None]
    t = cluster[mesh.triangles.astype(np.int64)]
    t = t[(t[:, 0] != t[:, 1]) & (t[:, 1] != t[:, 2]) & (t[:, 0] != t[:, 2])]
    _, first = np.unique(np.sort(t, axis=1), axis=0, return_index=True)  # duplicates go, winding stays
    triangles = t[np.sort(first)]
    return TriangleMesh(merged.astype(np.float32), triangles.astype(np.uint32))


def thinned(mesh: TriangleMesh, max_triangles: int = MAX_TRIANGLES) -> TriangleMesh:
    """The mesh with at most ``max_triangles`` triangles: the finest clustering grid that fits (a
    bisection on the cell size over the bounding box); unchanged when it fits already."""
    if len(mesh.triangles) <= max_triangles:
        return mesh
    extent = float(np.ptp(mesh.vertices, axis=0).max()) or 1.0
    low, high, best = extent / 1e4, extent, None
    for _ in range(14):
        cell = np.sqrt(low * high)
        candidate = _cluster(mesh, cell)
        if len(candidate.triangles) <= max_triangles:
            best, high = candidate, cell
        else:
            low = cell
    return best if best is not None else _cluster(mesh, extent)
