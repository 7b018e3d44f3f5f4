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
import os
import uuid
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd
import rerun as rr
import rerun.blueprint as rrb
from rerun.urdf import UrdfJoint, UrdfTree

from pipeline.artifacts import ACTION_PREFIX as A
from pipeline.artifacts import EVALUATION_SUMMARY, TRAJECTORIES, read_evaluation_summary, read_trajectories
from pipeline.artifacts import JOINT_POSITION_PREFIX as Q
from robots.geometry import MOVABLE_JOINT_TYPES, axis_angle_matrices, parse_numbers, rpy_to_matrix_expanded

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
    column names no joint of the URDF, or a requested domain is not in the table.
    """
    eval_dir, out_path = Path(eval_dir), Path(out_path)
    urdf_path = eval_dir / "robot.urdf"
    table, tree, q_joints, a_joints, domains, episode_ids = _read_episodes(eval_dir, episodes, domains)
    summary_path = eval_dir / EVALUATION_SUMMARY
    summary = read_evaluation_summary(eval_dir) if summary_path.is_file() else None
    title = f"{summary.robot} / {summary.task}" if summary else f"{tree.name} / {eval_dir.name}"
    lo_m, hi_m = _swept_bounds_m(tree, _visual_boxes(urdf_path), _joint_values(tree, table, q_joints))
    spacing_m = max(MIN_SPACING_M, 1.5 * float(hi_m[1] - lo_m[1]))

    out_path.parent.mkdir(parents=True, exist_ok=True)
    tmp_path = out_path.with_name(f".{out_path.name}.{uuid.uuid4().hex}.tmp")
    rec = rr.RecordingStream(application_id, recording_id=uuid.uuid4())
    try:
        rec.save(tmp_path)
        rec.send_recording_name(title)
        rec.log("/", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)  # URDFs are z-up
        for k in episode_ids:
            for i, domain in enumerate(domains):
                rows = table[(table["domain"] == domain) & (table["episode"] == k)]
                if rows.empty:
                    continue
                prefix = ["episode_" + str(k), domain]
                color = PALETTE_RGB[i % len(PALETTE_RGB)]
                offset_m = [0.0, i * spacing_m, 0.0]
                _log_robot(rec, urdf_path, prefix, f"episode_{k}/domain_{i}/", offset_m, rows, q_joints)
                rec.log(
                    rr.new_entity_path([*prefix, "label"]),
                    rr.Points3D([[0.0, offset_m[1], float(hi_m[2]) + 0.15]], labels=[domain], colors=[color]),
                    static=True,
                )
                _log_series(rec, prefix, domain, color, rows, q_joints, a_joints)
        row_hi_m = hi_m + np.array([0.0, (len(domains) - 1) * spacing_m, 0.15])  # the row's far end and labels
        blueprint = _blueprint(episode_ids, domains, tree, q_joints, a_joints, _eye(lo_m, row_hi_m))
        rec.send_blueprint(blueprint, make_active=True, make_default=True)
        rec.flush()
        rec.disconnect()  # closes the file sink and writes the footer
        os.replace(tmp_path, out_path)
    except BaseException:
        rec.disconnect()
        tmp_path.unlink(missing_ok=True)
        raise
    return out_path


def _read_episodes(
    eval_dir: Path, episodes: int, domains: list[str] | None
) -> tuple[pd.DataFrame, UrdfTree, list[str], list[str], list[str], list]:
    """The trajectory rows to record (sorted), the URDF tree, the joint and action columns' joints,
    the domains and the episode ids; ValueError naming the file for anything missing."""
    traj_path, urdf_path = eval_dir / TRAJECTORIES, eval_dir / "robot.urdf"
    for path in (traj_path, urdf_path):
        if not path.is_file():
            raise ValueError(f"{path}: missing; a recording needs an evaluate output folder with {path.name}")
    table = read_trajectories(eval_dir)
    tree = UrdfTree.from_file_path(urdf_path)
    q_joints = [c.removeprefix(Q) for c in table.columns if c.startswith(Q)]
    a_joints = [c.removeprefix(A) for c in table.columns if c.startswith(A)]
    unknown = [j for j in q_joints if tree.get_joint_by_name(j) is None]
    if unknown:
        raise ValueError(f"{traj_path}: {Q} columns {unknown} name no joint of {urdf_path}")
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
    urdf_path: Path,
    prefix: list[str],
    frame_prefix: str,
    offset_m: list[float],
    rows: pd.DataFrame,
    q_joints: list[str],
) -> None:
    # One tree per copy: the frame prefix keeps the copies' link frames apart.
    tree = UrdfTree.from_file_path(urdf_path, frame_prefix=frame_prefix)
    robot_path = rr.new_entity_path([*prefix, "robot"])
    # The loader's entity_path_prefix is escaped as a single path part, so we re-root its chunks instead.
    # Its static joint transforms are left out: static data would shadow our per-step ones.
    rec.send_chunks(
        c.with_entity_path(robot_path + c.entity_path)
        for c in tree.stream(include_joint_transforms=False)
        if "/collision_geometries/" not in c.entity_path
    )
    rec.log(
        robot_path + "/placement",
        rr.Transform3D(translation=offset_m, parent_frame="tf#/", child_frame=frame_prefix + tree.root_link().name),
        static=True,
    )
    values = _joint_values(tree, rows, q_joints)
    indexes = _time_columns(rows)
    for joint in tree.joints():
        path = robot_path + "/joint_tf/" + rr.escape_entity_path_part(joint.name)
        if joint.name in values:
            rec.send_columns(
                path, indexes=indexes, columns=joint.compute_transform_columns(values[joint.name], clamp=False)
            )
        else:  # fixed, or not recorded: its rest pose
            rec.log(path, joint.compute_transform(0.0, clamp=False), static=True)


def _log_series(
    rec: rr.RecordingStream,
    prefix: list[str],
    domain: str,
    color: tuple[int, int, int],
    rows: pd.DataFrame,
    q_joints: list[str],
    a_joints: list[str],
) -> None:
    indexes = _time_columns(rows)
    series = [(["joints", j], Q + j) for j in q_joints] + [(["actions", j], A + j) for j in a_joints]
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


def _blueprint(
    episode_ids: Sequence[int],
    domains: list[str],
    tree: UrdfTree,
    q_joints: list[str],
    a_joints: list[str],
    eye: rrb.EyeControls3D,
) -> rrb.Blueprint:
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
    for k in episode_ids:
        joints = rrb.Grid(*[overlay(k, ["joints", j], f"{j} [{unit(j)}]") for j in q_joints], name="joint positions")
        actions = rrb.Grid(*[overlay(k, ["actions", j], f"{j} action [-1, 1]") for j in a_joints], name="actions")
        plots = rrb.Vertical(
            rrb.Tabs(joints, actions), overlay(k, ["reward"], "reward", legend=True), row_shares=[3, 1]
        )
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
