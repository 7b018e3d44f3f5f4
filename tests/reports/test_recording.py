"""The Rerun recording of an evaluate folder, read back with Rerun's own chunk reader (no simulator, no viewer)."""

from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pytest
import rerun as rr
from rerun.chunk import RrdReader

import reports.recording as recording
from reports.recording import write_recording

ODD = "proxy-my profile/<x>"  # a user-named profile: space, slash and brackets all need escaping
LENGTHS = {("mujoco", 0): 5, ("mujoco", 1): 4, (ODD, 0): 3, (ODD, 1): 6}  # early terminations differ
DT_S = 0.02
URDF = """<robot name="two_link">
  <link name="base"><visual><geometry><box size="0.2 0.2 0.1"/></geometry></visual></link>
  <link name="arm"><visual><origin xyz="0.25 0 0"/><geometry><cylinder radius="0.02" length="0.5"/></geometry></visual></link>
  <link name="tip"><visual><geometry><sphere radius="0.03"/></geometry></visual></link>
  <joint name="yaw" type="revolute"><parent link="base"/><child link="arm"/><origin xyz="0 0 0.1"/>
    <axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="1" velocity="1"/></joint>
  <joint name="slide" type="prismatic"><parent link="arm"/><child link="tip"/><origin xyz="0.5 0 0"/>
    <axis xyz="1 0 0"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
</robot>
"""


def yaw_rad(step: int) -> float:
    return step * math.pi / 4  # step 2 -> pi/2


def slide_m(step: int) -> float:
    return 0.1 * step


@pytest.fixture
def eval_dir(tmp_path: Path) -> Path:
    rows = [
        {
            "domain": domain,
            "backend": "mujoco" if domain == "mujoco" else "proxy",
            "episode": episode,
            "step": step,
            "time_s": step * DT_S,
            "reward": 0.5 + 0.01 * step,
            "q/yaw": yaw_rad(step),
            "q/slide": slide_m(step),
            "a/yaw": -1.0 + 0.1 * step,
            "a/slide": 0.2,
        }
        for (domain, episode), length in LENGTHS.items()
        for step in range(length)
    ]
    out = tmp_path / "eval"
    out.mkdir()
    pd.DataFrame(rows).to_parquet(out / "trajectories.parquet")
    (out / "robot.urdf").write_text(URDF)
    return out


def entity(*parts: str) -> str:
    return rr.new_entity_path(list(parts))


def read_back(path: Path) -> dict[str, list[pa.RecordBatch]]:
    """Record batches of the file's recording store, by (escaped) entity path."""
    batches = defaultdict(list)
    for chunk in RrdReader(path).stream():
        batches[chunk.entity_path].append(chunk.to_record_batch())
    return batches


def column(batches: list[pa.RecordBatch], name: str) -> list:
    return [value for batch in batches if name in batch.schema.names for value in batch.column(name).to_pylist()]


@pytest.fixture
def written(eval_dir: Path, tmp_path: Path) -> tuple[Path, dict[str, list[pa.RecordBatch]]]:
    out = write_recording(eval_dir, tmp_path / "out" / "eval.rrd")
    return out, read_back(out)


def test_every_domain_and_joint_has_its_entities(written):
    out, batches = written
    for episode in (0, 1):
        for domain in ("mujoco", ODD):
            for joint in ("yaw", "slide"):
                for kind in ("joints", "actions"):
                    assert entity(f"episode_{episode}", domain, kind, joint) in batches
                assert entity(f"episode_{episode}", domain, "robot", "joint_tf", joint) in batches
            assert entity(f"episode_{episode}", domain, "reward") in batches
            assert entity(f"episode_{episode}", domain, "label") in batches
            for link in ("base", "arm", "tip"):  # the URDF loader's visuals, re-rooted under the domain
                prefix = entity(f"episode_{episode}", domain, "robot", "two_link", "visual_geometries", link)
                assert any(path.startswith(prefix + "/") for path in batches)
    assert not any("collision_geometries" in path for path in batches)
    # The odd name is one escaped path part, not three nested entities.
    assert not any(path.startswith("/episode_0/proxy-my/") or "profile/<x>" in path for path in batches)
    reader = RrdReader(out)
    assert len(reader.recordings()) == 1 and len(reader.blueprints()) == 1
    assert len(reader.store()) > 0  # the footer/manifest is complete (the lazy store needs it)


def test_one_scalar_sample_per_step_on_both_timelines(written):
    _, batches = written
    for (domain, episode), length in LENGTHS.items():
        for parts in (["joints", "yaw"], ["joints", "slide"], ["actions", "yaw"], ["reward"]):
            series = batches[entity(f"episode_{episode}", domain, *parts)]
            scalars = column(series, "Scalars:scalars")
            assert len(scalars) == length
            assert column(series, "step") == list(range(length))
            times = [t for b in series if "sim_time" in b.schema.names for t in b.column("sim_time").cast(pa.int64())]
            assert [t.as_py() for t in times] == [round(step * DT_S * 1e9) for step in range(length)]
        yaw = column(batches[entity(f"episode_{episode}", domain, "joints", "yaw")], "Scalars:scalars")
        np.testing.assert_allclose(np.ravel(yaw), [yaw_rad(s) for s in range(length)])
        names = column(batches[entity(f"episode_{episode}", domain, "reward")], "SeriesLines:names")
        assert names == [[domain]]  # the legend of the overlaid plots reads the domain name


def test_joint_transforms_follow_the_joint_values(written):
    _, batches = written
    tf = batches[entity("episode_0", ODD, "robot", "joint_tf", "yaw")]
    steps = column(tf, "step")
    assert steps == list(range(LENGTHS[(ODD, 0)]))
    at = steps.index(2)  # yaw = pi/2 about z, after the joint origin's 0.1 m lift
    np.testing.assert_allclose(
        column(tf, "Transform3D:quaternion")[at][0], [0, 0, math.sin(math.pi / 4), math.cos(math.pi / 4)], atol=1e-6
    )
    np.testing.assert_allclose(column(tf, "Transform3D:translation")[at][0], [0, 0, 0.1], atol=1e-6)
    assert column(tf, "Transform3D:parent_frame")[at] == ["episode_0/domain_1/base"]
    assert column(tf, "Transform3D:child_frame")[at] == ["episode_0/domain_1/arm"]

    slide = batches[entity("episode_0", ODD, "robot", "joint_tf", "slide")]
    np.testing.assert_allclose(column(slide, "Transform3D:translation")[2][0], [0.5 + slide_m(2), 0, 0], atol=1e-6)
    np.testing.assert_allclose(column(slide, "Transform3D:quaternion")[2][0], [0, 0, 0, 1], atol=1e-6)


def test_copies_are_placed_side_by_side(written):
    _, batches = written
    offsets = []
    for i, domain in enumerate(("mujoco", ODD)):
        placement = batches[entity("episode_1", domain, "robot", "placement")]
        assert column(placement, "Transform3D:parent_frame") == [["tf#/"]]
        assert column(placement, "Transform3D:child_frame") == [[f"episode_1/domain_{i}/base"]]
        offsets.append(column(placement, "Transform3D:translation")[0][0])
    assert offsets[0] == [0, 0, 0]
    assert offsets[1][0] == offsets[1][2] == 0 and offsets[1][1] >= recording.MIN_SPACING_M


def test_episode_and_domain_selection(eval_dir, tmp_path):
    batches = read_back(write_recording(eval_dir, tmp_path / "one.rrd", episodes=1, domains=[ODD]))
    prefixes = {path.split("/")[1] for path in batches if path.startswith("/episode_")}
    assert prefixes == {"episode_0"}
    assert entity("episode_0", ODD, "reward") in batches and entity("episode_0", "mujoco", "reward") not in batches
    with pytest.raises(ValueError, match="pybullet"):
        write_recording(eval_dir, tmp_path / "none.rrd", domains=["pybullet"])


@pytest.mark.parametrize("name", ["robot.urdf", "trajectories.parquet"])
def test_a_missing_input_is_a_readable_error(eval_dir, tmp_path, name):
    (eval_dir / name).unlink()
    with pytest.raises(ValueError, match=name.replace(".", r"\.")) as error:
        write_recording(eval_dir, tmp_path / "out" / "eval.rrd")
    assert "\n" not in str(error.value)
    assert not (tmp_path / "out").exists()


def test_a_joint_column_unknown_to_the_urdf_is_an_error(eval_dir, tmp_path):
    table = pd.read_parquet(eval_dir / "trajectories.parquet").assign(**{"q/elbow": 0.0})
    table.to_parquet(eval_dir / "trajectories.parquet")
    with pytest.raises(ValueError, match="elbow"):
        write_recording(eval_dir, tmp_path / "eval.rrd")


def test_a_failure_while_writing_leaves_nothing_behind(eval_dir, tmp_path, monkeypatch):
    out = tmp_path / "out" / "eval.rrd"
    write_recording(eval_dir, out)
    before = out.read_bytes()

    def boom(*args, **kwargs):
        raise RuntimeError("boom")

    monkeypatch.setattr(recording, "_log_series", boom)
    with pytest.raises(RuntimeError, match="boom"):
        write_recording(eval_dir, out)
    assert out.read_bytes() == before  # the previous file is untouched
    assert [p.name for p in out.parent.iterdir()] == ["eval.rrd"]  # and no temporary sibling is left
