"""A Rerun recording (``.rrd``) of an evaluate output folder: every domain's robot side by side, replaying
the paired episodes, next to joint, action and reward plots overlaid across domains.

Reads files only (``trajectories.parquet``, ``robot.urdf``, optionally ``summary.json``); no simulator.

Open the file with the viewer that ships with the ``rerun-sdk`` wheel (``.venv/bin/rerun``)::

    rerun FILE.rrd                 # native viewer, needs a display
    rerun --web-viewer FILE.rrd    # no display: open http://localhost:9090 in a browser; the page streams
                                   # the data from the gRPC server on port 9876, so on a remote machine
                                   # forward both: ssh -L 9090:localhost:9090 -L 9876:localhost:9876 HOST

Write one from the command line with ``python -m reports.recording EVAL_DIR [OUT.rrd]``.

Layout. Episodes are kept apart by entity path, all on the same two timelines (``sim_time``: simulated
seconds since the episode start, ``step``: control step). We chose this over one timeline per episode
because the viewer shows data of the selected timeline only: per-episode timelines would hide every
other episode and make the user hunt through the timeline menu, while a path prefix lets the default
blueprint give each episode its own tab, all playing from t = 0 under one time cursor. Per episode
``k`` and domain ``D`` (each part escaped by :func:`rerun.new_entity_path`, so user-named profiles with
spaces or slashes stay one path part)::

    /episode_<k>/<D>/robot/<robot>/visual_geometries/...  URDF visuals (static, from Rerun's URDF loader)
    /episode_<k>/<D>/robot/placement                      static offset of this copy along +y
    /episode_<k>/<D>/robot/joint_tf/<joint>               joint transform, parent link -> child link frame
    /episode_<k>/<D>/label                                the domain name, drawn above the robot
    /episode_<k>/<D>/joints/<joint>                       joint position (rad, or m for prismatic joints)
    /episode_<k>/<D>/actions/<joint>                      normalised policy action
    /episode_<k>/<D>/reward                               per-step reward

The robot copies use Rerun's named transform frames (``episode_<k>/domain_<i>/<link>``): the URDF loader
attaches each visual to its link's frame, we log each joint's transform between the two link frames per
step, and the root link's frame hangs off the root entity frame ``tf#/`` at ``i * spacing`` along +y.
The spacing comes from the robot's swept width along y over the recorded states (visual primitives
only; meshes are not sized), so arms do not overlap. A domain whose episode ended early keeps its last
pose while the others play on. Collision geometry is dropped: it duplicates the visuals and z-fights.
"""

from __future__ import annotations

import argparse
import functools
import os
import tempfile
import uuid
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import rerun as rr
import rerun.blueprint as rrb
from rerun.urdf import UrdfJoint, UrdfTree

from pipeline.artifacts import ACTION_PREFIX as A
from pipeline.artifacts import EVALUATION_SUMMARY, TRAJECTORIES, read_evaluation_summary, read_trajectories
from pipeline.artifacts import JOINT_POSITION_PREFIX as Q
from pipeline.artifacts.evaluation import BASE_POSE_COLUMNS, FOOT_FORCE_PREFIX, trajectory_feet
from reports.meshes import MeshError, TriangleMesh, read_collada, thinned
from robots.geometry import MOVABLE_JOINT_TYPES, axis_angle_matrices, parse_numbers, rpy_to_matrix_expanded
from robots.urdf import RobotError, resolve_mesh_path

MIN_SPACING_M = 1.0
# Tableau-10: distinct at a glance, and the same colour marks a domain in every plot and label.
PALETTE_RGB = [
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
    (188, 189, 34),
    (23, 190, 207),
]


@dataclass(frozen=True)
class MeshVisual:
    link: str
    name: str
    """Entity path part: ``mesh_<index of the visual in its link>``."""
    mesh: TriangleMesh
    """In the link frame (the visual's origin and scale applied)."""
    normals: np.ndarray


@dataclass(frozen=True)
class Scene:
    """One recording's content: the rows to replay, and how the robot copies are drawn and placed."""

    table: pd.DataFrame
    """The trajectory rows recorded, sorted by domain, episode and step."""
    tree: UrdfTree
    q_joints: list[str]
    a_joints: list[str]
    feet: list[str]
    """Feet with contact columns (a legged evaluation), in column order."""
    domains: list[str]
    episode_ids: list
    urdf_path: Path
    """The URDF Rerun's loader reads: ``robot.urdf`` with its mesh paths resolved, COLLADA visuals out."""
    meshes: list[MeshVisual]
    """The COLLADA visuals, thinned, logged by us."""
    floating: bool
    """The table holds a floating base's pose (``BASE_POSE_COLUMNS``): the root frame moves per step."""
    spacing_m: float
    """Distance between neighbouring copies along +y."""
    lo_m: np.ndarray
    """Lower corner of the first copy's bounds over the recording (base motion included), m."""
    hi_m: np.ndarray
    label_z_m: float
    """Height of the domain labels above the robot's root (or base) frame."""


def write_recording(
    eval_dir: Path,
    out_path: Path,
    episodes: int = 3,
    domains: list[str] | None = None,
    application_id: str = "sim2real-eval",
) -> Path:
    """Write a Rerun recording of the first ``episodes`` paired episodes of ``domains`` (default: all, in
    the order of the table) to ``out_path`` and return it. The file is written to a temporary sibling
    and renamed, so ``out_path`` is either complete or untouched.

    Raises ``ValueError`` if ``trajectories.parquet`` or ``robot.urdf`` is missing, a ``q/<joint>``
    column names no joint of the URDF, a mesh path leaves its package, or a requested domain is not in
    the table.
    """
    eval_dir, out_path = Path(eval_dir), Path(out_path)
    for path in (eval_dir / TRAJECTORIES, eval_dir / "robot.urdf"):
        if not path.is_file():
            raise ValueError(f"{path}: missing; a recording needs an evaluate output folder with {path.name}")
    summary_path = eval_dir / EVALUATION_SUMMARY
    summary = read_evaluation_summary(eval_dir) if summary_path.is_file() else None
    with tempfile.TemporaryDirectory(prefix="recording-urdf-") as scratch:  # Rerun reads the meshes lazily
        scene = _scene(eval_dir, Path(scratch), episodes, domains)
        title = f"{summary.robot} / {summary.task}" if summary else f"{scene.tree.name} / {eval_dir.name}"
        _write(out_path, application_id, title, scene)
    return out_path


def _write(out_path: Path, application_id: str, title: str, scene: Scene) -> None:
    out_path.parent.mkdir(parents=True, exist_ok=True)
    tmp_path = out_path.with_name(f".{out_path.name}.{uuid.uuid4().hex}.tmp")
    rec = rr.RecordingStream(application_id, recording_id=uuid.uuid4())
    try:
        rec.save(tmp_path)
        rec.send_recording_name(title)
        rec.log("/", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)  # URDFs are z-up
        table = scene.table
        for k in scene.episode_ids:
            for i, domain in enumerate(scene.domains):
                rows = table[(table["domain"] == domain) & (table["episode"] == k)]
                if not rows.empty:
                    _log_copy(rec, scene, k, i, domain, rows)
        # The row's far end and its labels bound the camera's view.
        row_hi_m = scene.hi_m + np.array([0.0, (len(scene.domains) - 1) * scene.spacing_m, 0.15])
        rec.send_blueprint(_blueprint(scene, _eye(scene.lo_m, row_hi_m)), make_active=True, make_default=True)
        rec.flush()
        rec.disconnect()  # closes the file sink and writes the footer
        os.replace(tmp_path, out_path)
    except BaseException:
        rec.disconnect()
        tmp_path.unlink(missing_ok=True)
        raise


def _scene(eval_dir: Path, scratch: Path, episodes: int, domains: list[str] | None) -> Scene:
    """What to record and where each copy stands. The spacing comes from the robot's swept width along
    y (visual primitives and meshes); a floating base adds how far the bases wander along y, so copies
    never overlap whatever they do."""
    urdf_path, meshes = _renderable_urdf(eval_dir / "robot.urdf", scratch)
    table, tree, q_joints, a_joints, domains, episode_ids = _read_episodes(eval_dir, urdf_path, episodes, domains)
    boxes = _visual_boxes(urdf_path)
    for visual in meshes:  # sized by their vertices
        lo, hi = visual.mesh.vertices.min(axis=0), visual.mesh.vertices.max(axis=0)
        boxes.setdefault(visual.link, []).append(((lo + hi) / 2, np.zeros(3), (hi - lo) / 2))
    lo_m, hi_m = _swept_bounds_m(tree, boxes, _joint_values(tree, table, q_joints))
    spacing_m = max(MIN_SPACING_M, 1.5 * float(hi_m[1] - lo_m[1]))
    label_z_m = float(hi_m[2]) + 0.15
    floating = all(c in table.columns for c in BASE_POSE_COLUMNS)
    if floating:
        base = table[list(BASE_POSE_COLUMNS[:3])].to_numpy(float)
        base = base[np.all(np.isfinite(base), axis=1)]
        if len(base):
            spacing_m += float(np.ptp(base[:, 1]))
            lo_m, hi_m = lo_m + base.min(axis=0), hi_m + base.max(axis=0)
    feet = trajectory_feet(table)
    return Scene(
        table, tree, q_joints, a_joints, feet, domains, episode_ids, urdf_path, meshes, floating, spacing_m,
        lo_m, hi_m, label_z_m,
    )  # fmt: skip


def _log_copy(rec: rr.RecordingStream, scene: Scene, k: int, i: int, domain: str, rows: pd.DataFrame) -> None:
    """Domain ``domain``'s (the ``i``-th) copy in episode ``k``: robot, label and plots."""
    prefix = ["episode_" + str(k), domain]
    color = PALETTE_RGB[i % len(PALETTE_RGB)]
    offset_m = np.array([0.0, i * scene.spacing_m, 0.0])
    _log_robot(rec, scene, prefix, f"episode_{k}/domain_{i}/", offset_m, rows, color)
    label = rr.new_entity_path([*prefix, "label"])
    above_m = offset_m + [0.0, 0.0, scene.label_z_m]
    if scene.floating:  # the label follows the base, upright whatever the trunk does
        rec.log(label, rr.Points3D.from_fields(labels=[domain], colors=[color]), static=True)
        base_m = np.nan_to_num(rows[list(BASE_POSE_COLUMNS[:3])].to_numpy(float))
        rec.send_columns(label, indexes=_time_columns(rows), columns=rr.Points3D.columns(positions=base_m + above_m))
    else:
        rec.log(label, rr.Points3D([above_m], labels=[domain], colors=[color]), static=True)
    _log_series(rec, prefix, domain, color, rows, scene)


def _renderable_urdf(urdf_path: Path, scratch: Path) -> tuple[Path, list[MeshVisual]]:
    """``robot.urdf`` as Rerun's loader can draw it, written into ``scratch``, and its COLLADA visuals.

    Rerun's loader resolves ``package://`` through ROS_PACKAGE_PATH only ("Could not resolve package
    URI" otherwise, and the mesh is not drawn), so every mesh path is resolved here as the pipeline
    resolves it (``robots.urdf.resolve_mesh_path``: ROS_PACKAGE_PATH, the URDF's package, installed
    packages such as example-robot-data) and written absolute. COLLADA visuals are taken out and
    returned thinned (``reports.meshes``: the loader would embed each file whole in every copy). A
    mesh that is not found or not readable is left out with a note."""
    root = ET.parse(urdf_path).getroot()
    visuals, missing = [], []
    for link in root.iter("link"):
        for index, visual in enumerate(link.findall("visual")):
            mesh = visual.find("geometry/mesh")
            if mesh is None:
                continue
            name = mesh.get("filename", "")
            try:
                found = resolve_mesh_path(name, urdf_path.parent)
            except RobotError as exc:
                raise ValueError(f"{urdf_path}: link '{link.get('name')}': {exc}") from None
            if found is not None and found.suffix.lower() == ".dae":
                try:
                    shape = _thinned_collada(found, found.stat().st_mtime_ns)
                except MeshError as exc:
                    missing.append(str(exc))
                else:
                    visuals.append(_mesh_visual(link.get("name"), index, visual, mesh, shape))
                link.remove(visual)
                continue
            if found is None:
                missing.append(name)
                link.remove(visual)
            else:
                mesh.set("filename", str(found))
    if missing:
        print(f"note: recording: {len(missing)} mesh(es) not drawn, not found or unreadable: {', '.join(missing[:3])}")
    out = scratch / "robot.urdf"
    ET.ElementTree(root).write(out, encoding="unicode")
    return out, visuals


@functools.lru_cache(maxsize=64)
def _thinned_collada(path: Path, mtime_ns: int) -> TriangleMesh:
    """A COLLADA file read and thinned once per process (the Go1's trunk takes ~3 s); the modification
    time is part of the key, so a file changed on disk is read again."""
    return thinned(read_collada(path))


def _mesh_visual(link: str, index: int, visual: ET.Element, mesh: ET.Element, shape: TriangleMesh) -> MeshVisual:
    origin = visual.find("origin")
    xyz = _floats(origin, "xyz") if origin is not None else np.zeros(3)
    rpy = _floats(origin, "rpy") if origin is not None else np.zeros(3)
    scale = _floats(mesh, "scale") if mesh.get("scale") else np.ones(3)
    placed = shape.transformed(rpy_to_matrix_expanded(rpy), xyz, scale)
    return MeshVisual(link, f"mesh_{index}", placed, placed.normals())


def _read_episodes(
    eval_dir: Path, urdf_path: Path, episodes: int, domains: list[str] | None
) -> tuple[pd.DataFrame, UrdfTree, list[str], list[str], list[str], list]:
    """The trajectory rows to record (sorted), the URDF tree (of ``urdf_path``), the joint and action
    columns' joints, the domains and the episode ids; ValueError naming the file for anything wrong."""
    traj_path = eval_dir / TRAJECTORIES
    table = read_trajectories(eval_dir)
    tree = UrdfTree.from_file_path(urdf_path)
    q_joints = [c.removeprefix(Q) for c in table.columns if c.startswith(Q)]
    a_joints = [c.removeprefix(A) for c in table.columns if c.startswith(A)]
    unknown = [j for j in q_joints if tree.get_joint_by_name(j) is None]
    if unknown:
        raise ValueError(f"{traj_path}: {Q} columns {unknown} name no joint of {eval_dir / 'robot.urdf'}")
    all_domains = list(dict.fromkeys(table["domain"]))
    domains = all_domains if domains is None else list(domains)
    missing = [d for d in domains if d not in all_domains]
    if missing:
        raise ValueError(f"{traj_path}: no domain {missing}; it has {all_domains}")
    episode_ids = sorted(table["episode"].unique())[:episodes]
    table = table[table["domain"].isin(domains) & table["episode"].isin(episode_ids)]
    table = table.sort_values(["domain", "episode", "step"])
    if table.empty:
        raise ValueError(f"{traj_path}: no rows for episodes {episode_ids} of domains {domains}")
    return table, tree, q_joints, a_joints, domains, episode_ids


def _log_robot(
    rec: rr.RecordingStream,
    scene: Scene,
    prefix: list[str],
    frame_prefix: str,
    offset_m: np.ndarray,
    rows: pd.DataFrame,
    color: tuple[int, int, int],
) -> None:
    # One tree per copy: the frame prefix keeps the copies' link frames apart.
    tree = UrdfTree.from_file_path(scene.urdf_path, frame_prefix=frame_prefix)
    robot_path = rr.new_entity_path([*prefix, "robot"])
    # The loader's entity_path_prefix is escaped as a single path part, so we re-root its chunks instead.
    # Its static joint transforms are left out: static data would shadow our per-step ones.
    rec.send_chunks(
        c.with_entity_path(robot_path + c.entity_path)
        for c in tree.stream(include_joint_transforms=False)
        if "/collision_geometries/" not in c.entity_path
    )
    visuals = robot_path + "/" + rr.escape_entity_path_part(tree.name) + "/visual_geometries/"
    for visual in scene.meshes:  # tinted with the domain's colour, like its label and plot lines
        rec.log(
            visuals + rr.escape_entity_path_part(visual.link) + "/" + visual.name,
            rr.Mesh3D(
                vertex_positions=visual.mesh.vertices,
                triangle_indices=visual.mesh.triangles,
                vertex_normals=visual.normals,
                albedo_factor=[*color, 255],
            ),
            rr.CoordinateFrame(frame_prefix + visual.link),
            static=True,
        )
    _log_placement(rec, robot_path + "/placement", frame_prefix + tree.root_link().name, offset_m, rows, scene)
    values = _joint_values(tree, rows, scene.q_joints)
    indexes = _time_columns(rows)
    for joint in tree.joints():
        path = robot_path + "/joint_tf/" + rr.escape_entity_path_part(joint.name)
        if joint.name in values:
            rec.send_columns(
                path, indexes=indexes, columns=joint.compute_transform_columns(values[joint.name], clamp=False)
            )
        else:  # fixed, or not recorded: its rest pose
            rec.log(path, joint.compute_transform(0.0, clamp=False), static=True)


def _log_placement(
    rec: rr.RecordingStream, path: str, root_frame: str, offset_m: np.ndarray, rows: pd.DataFrame, scene: Scene
) -> None:
    """The root link's frame in the world: the copy's offset, and for a floating base the recorded base
    pose on top, per step. The base frame is the root link's: ``robots.urdf.floating_at`` refuses an
    offset between a massless root and the first massive link, the pipeline's base."""
    if not scene.floating:
        rec.log(path, rr.Transform3D(translation=offset_m, parent_frame="tf#/", child_frame=root_frame), static=True)
        return
    pose = np.nan_to_num(rows[list(BASE_POSE_COLUMNS)].to_numpy(float))  # a diverged step's NaNs
    quat_xyzw = pose[:, [4, 5, 6, 3]]  # Rerun's order; ours is wxyz
    norm = np.linalg.norm(quat_xyzw, axis=1, keepdims=True)
    quat_xyzw = np.where(norm > 0, quat_xyzw / np.where(norm > 0, norm, 1.0), [0.0, 0.0, 0.0, 1.0])
    n = len(rows)
    columns = rr.Transform3D.columns(
        translation=pose[:, :3] + offset_m,
        quaternion=quat_xyzw,
        parent_frame=["tf#/"] * n,
        child_frame=[root_frame] * n,
    )
    rec.send_columns(path, indexes=_time_columns(rows), columns=columns)


def _log_series(
    rec: rr.RecordingStream,
    prefix: list[str],
    domain: str,
    color: tuple[int, int, int],
    rows: pd.DataFrame,
    scene: Scene,
) -> None:
    indexes = _time_columns(rows)
    series = [(["joints", j], Q + j) for j in scene.q_joints] + [(["actions", j], A + j) for j in scene.a_joints]
    series += [(["foot_force", f], FOOT_FORCE_PREFIX + f) for f in scene.feet]
    for parts, column in [*series, (["reward"], "reward")]:
        path = rr.new_entity_path([*prefix, *parts])
        # Named after the domain, so overlaid plots have a legend that reads "mujoco", "pybullet", ...
        rec.log(path, rr.SeriesLines(names=[domain], colors=[color]), static=True)
        rec.send_columns(path, indexes=indexes, columns=rr.Scalars.columns(scalars=rows[column].to_numpy(float)))


def _time_columns(rows: pd.DataFrame) -> list[rr.TimeColumn]:
    # Rounded to whole nanoseconds: rerun would truncate float seconds (0.29 s -> 289999999 ns).
    sim_time_ns = np.round(rows["time_s"].to_numpy(float) * 1e9).astype("int64").astype("timedelta64[ns]")
    return [
        rr.TimeColumn("sim_time", duration=sim_time_ns),
        rr.TimeColumn("step", sequence=rows["step"].to_numpy("int64")),
    ]


def _joint_values(tree: UrdfTree, rows: pd.DataFrame, q_joints: list[str]) -> dict[str, np.ndarray]:
    """Per-step value (rad or m) of every moving joint that is recorded, directly or through a URDF mimic."""
    values = {j: rows[Q + j].to_numpy(float) for j in q_joints}
    for joint in tree.joints():
        mimic = joint.mimic
        if joint.name not in values and mimic is not None and mimic.joint in values:
            values[joint.name] = mimic.multiplier * values[mimic.joint] + mimic.offset
    return {name: v for name, v in values.items() if tree.get_joint_by_name(name).joint_type in MOVABLE_JOINT_TYPES}


def _eye(lo_m: np.ndarray, hi_m: np.ndarray) -> rrb.EyeControls3D:
    """An orbit camera on the centre of the row, from the front (+x), left (-y) and above, far enough back
    to see every copy: the viewer's own default frames the scene bounds from a fixed corner, which cut
    off the nearest robot of a long row."""
    centre_m, radius_m = (lo_m + hi_m) / 2, max(float(np.linalg.norm(hi_m - lo_m)) / 2, 0.5)
    direction = np.array([1.0, -0.6, 0.6]) / np.linalg.norm([1.0, -0.6, 0.6])
    return rrb.EyeControls3D(position=centre_m + 2.4 * radius_m * direction, look_target=centre_m, eye_up=(0, 0, 1))


def _blueprint(scene: Scene, eye: rrb.EyeControls3D) -> rrb.Blueprint:
    domains, tree = scene.domains, scene.tree

    def overlay(k: int, parts: list[str], name: str, legend: bool = False) -> rrb.TimeSeriesView:
        paths = [rr.new_entity_path([f"episode_{k}", d, *parts]) for d in domains]
        # One legend per tab is enough (colours are the same everywhere, and the 3D labels carry them
        # too); in every small plot of a grid it would hide the curves.
        return rrb.TimeSeriesView(
            name=name, origin=f"/episode_{k}", contents=paths, plot_legend=rrb.PlotLegend(visible=legend)
        )

    def unit(joint: str) -> str:
        return "m" if tree.get_joint_by_name(joint).joint_type == "prismatic" else "rad"

    tabs = []
    for k in scene.episode_ids:
        joints = [overlay(k, ["joints", j], f"{j} [{unit(j)}]") for j in scene.q_joints]
        actions = [overlay(k, ["actions", j], f"{j} action [-1, 1]") for j in scene.a_joints]
        grids = [rrb.Grid(*joints, name="joint positions"), rrb.Grid(*actions, name="actions")]
        if scene.feet:
            forces = [overlay(k, ["foot_force", f], f"{f} normal force [N]") for f in scene.feet]
            grids.insert(0, rrb.Grid(*forces, name="foot contact forces"))
        plots = rrb.Vertical(rrb.Tabs(*grids), overlay(k, ["reward"], "reward", legend=True), row_shares=[3, 1])
        robots = rrb.Spatial3DView(name=f"episode {k}: robots", origin=f"/episode_{k}", eye_controls=eye)
        tabs.append(rrb.Horizontal(robots, plots, name=f"episode {k}"))
    return rrb.Blueprint(rrb.Tabs(*tabs), rrb.TimePanel(timeline="sim_time"), collapse_panels=False)


def _visual_boxes(urdf_path: Path) -> dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]]:
    """Per link, its visuals as (origin xyz, origin rpy, half extents in m) of their bounding boxes."""
    boxes: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
    for link in ET.parse(urdf_path).getroot().iter("link"):
        for visual in link.iter("visual"):
            origin = visual.find("origin")
            xyz = _floats(origin, "xyz") if origin is not None else np.zeros(3)
            rpy = _floats(origin, "rpy") if origin is not None else np.zeros(3)
            geometry = visual.find("geometry")
            shape = geometry[0] if geometry is not None and len(geometry) else None
            if shape is None:
                continue
            if shape.tag == "box":
                half = _floats(shape, "size") / 2
            elif shape.tag in ("cylinder", "capsule"):
                radius, length = float(shape.get("radius", 0)), float(shape.get("length", 0))
                half = np.array([radius, radius, length / 2 + (radius if shape.tag == "capsule" else 0)])
            elif shape.tag == "sphere":
                half = np.full(3, float(shape.get("radius", 0)))
            else:  # meshes: their size is unknown without loading them
                continue
            boxes.setdefault(link.get("name"), []).append((xyz, rpy, half))
    return boxes


def _floats(element: ET.Element, attribute: str) -> np.ndarray:
    text = element.get(attribute)
    return np.array(parse_numbers(text)) if text else np.zeros(3)


def _swept_bounds_m(
    tree: UrdfTree, boxes: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]], values: dict[str, np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned bounds (lo, hi), in the root link's frame, of the visuals over the recorded states.

    Forward kinematics in numpy, vectorised over states; at most ~2000 states are used, which is plenty
    for a bounding box and keeps long tables fast.
    """
    n = len(next(iter(values.values()))) if values else 1
    take = np.unique(np.linspace(0, n - 1, min(n, 2000)).astype(int))
    values = {name: v[take] for name, v in values.items()}
    rot = {tree.root_link().name: np.broadcast_to(np.eye(3), (len(take), 3, 3))}
    pos = {tree.root_link().name: np.zeros((len(take), 3))}
    pending = list(tree.joints())
    while pending:  # parents before children, whatever the order of the file
        ready = [j for j in pending if j.parent_link in rot]
        if not ready:
            break  # a disconnected link; the loader would not draw it either
        for joint in ready:
            pending.remove(joint)
            _child_pose(joint, values.get(joint.name, np.zeros(len(take))), rot, pos)
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for link, link_boxes in boxes.items():
        if link not in rot:
            continue
        for xyz, rpy, half in link_boxes:
            centre = pos[link] + rot[link] @ xyz
            # Half extent of a rotated box along each world axis: sum_i |R[:, i]| * half_i.
            extent = np.abs(rot[link] @ rpy_to_matrix_expanded(rpy)) @ half
            lo, hi = np.minimum(lo, (centre - extent).min(axis=0)), np.maximum(hi, (centre + extent).max(axis=0))
    if not np.all(np.isfinite([lo, hi])):  # no sized visuals (meshes only) or non-finite states
        return np.zeros(3), np.zeros(3)
    return lo, hi


def _child_pose(joint: UrdfJoint, value: np.ndarray, rot: dict, pos: dict) -> None:
    r_parent, p_parent = rot[joint.parent_link], pos[joint.parent_link]
    r = r_parent @ rpy_to_matrix_expanded(np.array(joint.origin_rpy))
    p = p_parent + r_parent @ np.array(joint.origin_xyz)
    axis = np.array(joint.axis, float)
    axis = axis / (np.linalg.norm(axis) or 1.0)
    value = np.nan_to_num(value)
    if joint.joint_type in ("revolute", "continuous"):
        r = r @ axis_angle_matrices(axis, value)
    elif joint.joint_type == "prismatic":
        p = p + (r @ axis) * value[:, None]
    rot[joint.child_link], pos[joint.child_link] = r, p


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m reports.recording", description=__doc__.split("\n\n")[0])
    parser.add_argument("eval_dir", type=Path, help="an evaluate output folder")
    parser.add_argument("out", type=Path, nargs="?", help="the .rrd to write (default: EVAL_DIR/recording.rrd)")
    parser.add_argument("--episodes", type=int, default=3, help="paired episodes to record (default 3)")
    parser.add_argument("--domains", nargs="+", help="domains to record (default: all)")
    args = parser.parse_args(argv)
    try:
        out = write_recording(args.eval_dir, args.out or args.eval_dir / "recording.rrd", args.episodes, args.domains)
    except ValueError as error:
        parser.exit(2, f"error: {error}\n")
    print(f"-> {out}  (open: rerun {out}; without a display: rerun --web-viewer {out})")


if __name__ == "__main__":
    main()
