"""The Rerun recording of a legged evaluation: the Go1 drawn with its visual meshes (resolved from
example-robot-data, thinned), each domain's copy on its recorded floating base, and the per-foot
contact forces as series; read back with Rerun's chunk reader (no simulator, no viewer)."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import reports.recording as recording
import robots
from pipeline.artifacts.evaluation import foot_contact_column, foot_force_column
from reports.meshes import MAX_TRIANGLES
from reports.recording import write_recording
from tests.reports.test_recording import column, entity, read_back

DOMAINS = ("mujoco", "pybullet")
STEPS = 4
DT_S = 0.02
MESH_LINKS = ("trunk", "FR_hip", "FR_thigh", "FR_calf", "RL_calf")


def base_m(d: int, step: int) -> list[float]:
    return [0.1 * step, 0.05 * d * step, 0.3 - 0.01 * step]


def yaw_rad(d: int, step: int) -> float:
    return 0.2 * step * (1 + d)


def force_n(d: int, f: int, step: int) -> float:
    return 0.0 if (step + f + d) % 3 == 0 else 10.0 * (f + 1) + step


@pytest.fixture(scope="module")
def go1_eval(tmp_path_factory) -> Path:
    robot = robots.load("go1")
    rows = []
    for d, domain in enumerate(DOMAINS):
        for step in range(STEPS):
            row = {"domain": domain, "backend": domain, "episode": 0, "step": step, "time_s": (step + 1) * DT_S}
            row["reward"] = 0.0
            row |= {f"q/{j}": float(q) for j, q in zip(robot.joint_names, robot.default_pose, strict=True)}
            row |= {f"a/{j}": 0.0 for j in robot.joint_names}
            x, y, z = base_m(d, step)
            half = yaw_rad(d, step) / 2
            row |= {"base_pos_x": x, "base_pos_y": y, "base_pos_z": z}
            row |= {
                "base_quat_w": math.cos(half),
                "base_quat_x": 0.0,
                "base_quat_y": 0.0,
                "base_quat_z": math.sin(half),
            }
            for f, foot in enumerate(robot.foot_names):
                row[foot_force_column(foot)] = force_n(d, f, step)
                row[foot_contact_column(foot)] = force_n(d, f, step) > 0
            rows.append(row)
    out = tmp_path_factory.mktemp("go1") / "eval"
    out.mkdir()
    pd.DataFrame(rows).to_parquet(out / "trajectories.parquet")
    shutil.copyfile(robot.urdf.path, out / "robot.urdf")  # as the evaluate stage writes it: package:// meshes
    return out


@pytest.fixture(scope="module")
def written(go1_eval, tmp_path_factory):
    out = write_recording(go1_eval, tmp_path_factory.mktemp("rec") / "go1.rrd")
    return out, read_back(out)


def test_meshes_are_resolved_and_thinned_not_embedded_whole(go1_eval, tmp_path, capfd):
    out = write_recording(go1_eval, tmp_path / "go1.rrd")
    captured = capfd.readouterr()
    assert "Could not resolve package URI" not in captured.out + captured.err  # Rerun's loader, unaided
    assert "not drawn" not in captured.out
    # Two Go1 copies with the meshes embedded whole weigh 65 MB (the trunk alone is a 28.8 MB .dae).
    assert out.stat().st_size < 8e6


def test_every_copy_draws_the_go1_meshes_in_its_link_frames(written):
    _, batches = written
    assert not any("Asset3D:blob" in b.schema.names for chunks in batches.values() for b in chunks)
    for i, domain in enumerate(DOMAINS):
        for link in MESH_LINKS:
            mesh = batches[entity("episode_0", domain, "robot", "go1", "visual_geometries", link, "mesh_0")]
            vertices = column(mesh, "Mesh3D:vertex_positions")[0]
            assert len(vertices) > 100 and len(column(mesh, "Mesh3D:triangle_indices")[0]) <= MAX_TRIANGLES
            assert column(mesh, "CoordinateFrame:frame") == [[f"episode_0/domain_{i}/{link}"]]


def test_the_trunk_mesh_is_the_thinned_collada_file(written):
    _, batches = written
    robot = robots.load("go1")
    path = Path(robot.urdf.meshes["trunk/visual/0"])
    expected = recording._thinned_collada(path, path.stat().st_mtime_ns)  # thinned(read_collada(path)), cached
    mesh = batches[entity("episode_0", "mujoco", "robot", "go1", "visual_geometries", "trunk", "mesh_0")]
    np.testing.assert_allclose(np.array(column(mesh, "Mesh3D:vertex_positions")[0]), expected.vertices, atol=1e-6)
    # The Go1's trunk is 0.43 m long (x), 0.19 m wide: its file says Y_UP, its geometry is z-up already.
    extent = np.ptp(expected.vertices, axis=0)
    assert extent[0] > 2 * extent[1] > 2 * extent[2] * 0.6


def test_each_copy_stands_on_its_recorded_floating_base(written):
    _, batches = written
    offsets = []
    for d, domain in enumerate(DOMAINS):
        placement = batches[entity("episode_0", domain, "robot", "placement")]
        assert column(placement, "step") == list(range(STEPS))
        assert column(placement, "Transform3D:parent_frame") == [["tf#/"]] * STEPS
        assert column(placement, "Transform3D:child_frame") == [[f"episode_0/domain_{d}/base"]] * STEPS
        translation = np.array([t[0] for t in column(placement, "Transform3D:translation")])
        offset = translation - [base_m(d, s) for s in range(STEPS)]
        np.testing.assert_allclose(offset - offset[0], 0.0, atol=1e-6)  # a fixed offset per copy (float32)
        offsets.append(offset[0])
        quat_xyzw = np.array([q[0] for q in column(placement, "Transform3D:quaternion")])
        half = np.array([yaw_rad(d, s) / 2 for s in range(STEPS)])
        np.testing.assert_allclose(quat_xyzw[:, 2:], np.stack([np.sin(half), np.cos(half)], axis=1), atol=1e-6)
    assert offsets[0][1] == 0 and offsets[1][1] >= recording.MIN_SPACING_M  # side by side along +y
    # The copies' rows never overlap: the second copy is offset by at least how far the bases wander.
    assert offsets[1][1] >= recording.MIN_SPACING_M + 0.05 * (STEPS - 1) - 1e-6


def test_foot_contact_forces_are_series_per_foot_and_domain(written):
    _, batches = written
    for d, domain in enumerate(DOMAINS):
        for f, foot in enumerate(robots.load("go1").foot_names):
            series = batches[entity("episode_0", domain, "foot_force", foot)]
            np.testing.assert_allclose(
                np.ravel(column(series, "Scalars:scalars")), [force_n(d, f, s) for s in range(STEPS)]
            )
            assert column(series, "SeriesLines:names") == [[domain]]
