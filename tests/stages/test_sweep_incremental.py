"""Sweeps that cost only what changed (issue 15, item 7): each cell records content hashes of its
inputs (resolved config, code, robot files, package versions), and a rerun over the same folder runs
only the cells whose hash changed, re-evaluates without training a cell whose evaluation inputs alone
changed, and retries failed cells. Before the hashes, a rerun skipped every finished cell, whatever
had changed."""

from __future__ import annotations

import dataclasses
import json
import shutil

import pandas as pd
import pytest

from pipeline.artifacts import CellRecord, StageError, read_cell, write_cell
from pipeline.stages import sweep as sweep_stage
from pipeline.stages import sweep_cells
from pipeline.stages.sweep import grid, sweep
from randomization import PRESETS
from tests.stages.test_sweep import tiny_sweep

LEVELS = ("none", 1.0)
"""A preset, which ignores the config's own [randomization], and a scale on it, which does not: an
edit of [randomization] changes the second level's cells only."""


@pytest.fixture(scope="module")
def first_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("incremental") / "sweep"
    return out, sweep(tiny_sweep(levels=LEVELS), out, executor="process", workers=1, progress=False)


@pytest.fixture
def rerun(first_run, tmp_path, monkeypatch):
    """A copy of the first run's folder, and the names of the cells a sweep over it runs."""
    out = tmp_path / "sweep"
    shutil.copytree(first_run[0], out)
    ran = []
    original = sweep_stage.run_cell

    def counted(config, cell, policy=None, threads=0):
        ran.append(cell.name)
        return original(config, cell, policy, threads)

    monkeypatch.setattr(sweep_stage, "run_cell", counted)
    return out, ran


def _stamps(out):
    return {p.parent.name: p.stat().st_mtime_ns for p in out.glob("cells/*/cell.json")}


def test_every_cell_records_its_hashes(first_run):
    out, summary = first_run
    for cell in grid(tiny_sweep(levels=LEVELS)):
        record = read_cell(out / "cells" / cell.name)
        assert record.ok and len(record.train_hash) == 64 and len(record.inputs_hash) == 64
    hashes = {(c["train_hash"], c["inputs_hash"]) for c in summary["cells"]}
    assert len(hashes) == 2  # the two cells differ in their DR level


def test_a_rerun_with_nothing_changed_runs_no_cell(rerun, first_run, capsys):
    out, ran = rerun
    stamps = _stamps(out)
    again = sweep(tiny_sweep(levels=LEVELS), out, executor="process", workers=1, progress=True)
    assert ran == [] and _stamps(out) == stamps
    assert json.dumps(again["levels"]) == json.dumps(first_run[1]["levels"])  # NaN bounds: one seed
    assert "sweep: 0 of 2 cells changed" in capsys.readouterr().err


def test_an_edit_of_one_levels_inputs_reruns_only_its_cells(rerun, capsys):
    out, ran = rerun
    stamps = _stamps(out)
    edited = dataclasses.replace(tiny_sweep(levels=LEVELS), randomization=PRESETS["medium"])
    sweep(edited, out, executor="process", workers=1, progress=True)
    assert ran == ["1.0-seed1"]
    assert _stamps(out)["none-seed1"] == stamps["none-seed1"] and _stamps(out)["1.0-seed1"] != stamps["1.0-seed1"]
    assert "sweep: 1 of 2 cells changed" in capsys.readouterr().err
    config = json.loads((out / "cells" / "1.0-seed1" / "policy" / "config.json").read_text())
    assert config["randomization"] == PRESETS["medium"].to_dict()  # retrained with the edited ranges


def test_a_new_seed_runs_only_its_cells(rerun):
    """The grid's axes (levels, seeds, memory) are not a cell's inputs: a new seed leaves the others."""
    out, ran = rerun
    sweep(tiny_sweep(levels=LEVELS, seeds=(1, 2)), out, executor="process", workers=1, progress=False)
    assert sorted(ran) == ["1.0-seed2", "none-seed2"]


def test_a_new_target_evaluates_again_without_training(rerun, first_run, monkeypatch):
    """Only the evaluation inputs changed: the policy each cell has is evaluated again (every target:
    the evaluate stage's summary draws its bootstrap over the targets in order, so adding one to an
    existing evaluation would not give the numbers a fresh one gives)."""
    from pipeline.stages import train as train_stage

    def forbidden(*args, **kwargs):
        raise AssertionError("a cell whose training inputs did not change was trained again")

    monkeypatch.setattr(train_stage, "train", forbidden)
    out, ran = rerun
    policy = {p.name: p.read_bytes() for p in (out / "cells" / "none-seed1" / "policy").iterdir() if p.is_file()}
    config = tiny_sweep(levels=LEVELS)
    more = dataclasses.replace(
        config, sweep=dataclasses.replace(config.sweep, targets=["pybullet", "proxy-mild", "proxy-moderate"])
    )
    summary = sweep(more, out, executor="process", workers=1, progress=False)
    assert sorted(ran) == ["1.0-seed1", "none-seed1"]
    episodes = pd.read_parquet(out / "cells" / "none-seed1" / "eval" / "episodes.parquet")
    assert set(episodes["domain"]) >= {"pybullet", "proxy-mild", "proxy-moderate"}
    assert "proxy-moderate" in summary["levels"]["none"]
    kept = {p.name: p.read_bytes() for p in (out / "cells" / "none-seed1" / "policy").iterdir() if p.is_file()}
    assert kept == policy  # the very policy files, not a new training
    record = read_cell(out / "cells" / "none-seed1")
    before = next(c for c in first_run[1]["cells"] if c["cell"] == "none-seed1")
    assert record.train.to_dict() == before["train"] and record.train_hash == before["train_hash"]
    assert record.inputs_hash != before["inputs_hash"]


def test_a_failed_cell_is_run_again_and_only_it(rerun):
    out, ran = rerun
    cell_dir = out / "cells" / "none-seed1"
    failed = CellRecord(cell="none-seed1", level="none", seed=1, status="failed", error="RuntimeError: injected")
    shutil.rmtree(cell_dir)
    cell_dir.mkdir()
    write_cell(cell_dir, failed)
    summary = sweep(tiny_sweep(levels=LEVELS), out, executor="process", workers=1, progress=False)
    assert ran == ["none-seed1"]
    assert {c["cell"]: c["status"] for c in summary["cells"]} == {"none-seed1": "ok", "1.0-seed1": "ok"}


def test_a_code_change_reruns_every_cell(first_run, monkeypatch):
    """The code digest is part of every cell's hashes; judged by the plan, without running a cell."""
    out, _ = first_run
    config = tiny_sweep(levels=LEVELS)
    jobs, why = sweep_stage._plan(config, grid(config), out)
    assert jobs == [] and why["unchanged"] == 2
    monkeypatch.setattr(sweep_cells, "source_digest", lambda: "another version of the code")
    jobs, why = sweep_stage._plan(config, grid(config), out)
    assert [j.cell.name for j in jobs] == ["none-seed1", "1.0-seed1"] and why["changed"] == 2
    assert all(j.policy is None for j in jobs)  # retrained, not only re-evaluated


def test_analyse_only_summarises_old_cells_after_a_code_change_without_running_one(rerun, first_run, monkeypatch):
    """After a code change every cell is out of date; --analyse-only runs none of them and gives the
    summary of the cells as they are. Without a sweep folder it is one StageError line."""
    out, ran = rerun
    (out / "summary.json").unlink()
    monkeypatch.setattr(sweep_cells, "source_digest", lambda: "another version of the code")
    again = sweep(tiny_sweep(levels=LEVELS), out, executor="process", workers=1, progress=False, analyse_only=True)
    assert ran == [] and (out / "summary.json").is_file()
    assert json.dumps(again["levels"]) == json.dumps(first_run[1]["levels"])
    with pytest.raises(StageError, match="holds no sweep cells"):
        sweep(tiny_sweep(levels=LEVELS), out.parent / "nothing", analyse_only=True)
    assert not (out.parent / "nothing").exists()


def test_what_the_code_digest_covers(tmp_path):
    """Every module of pipeline/, robots/ and randomization/ but the driver-only ones; reports/ not
    at all; a user robot's files (here its URDF) are read at every call."""
    sources = {p.relative_to(sweep_cells.REPOSITORY).as_posix() for p in sweep_cells._cell_sources()}
    assert {
        "pipeline/stages/train.py",
        "pipeline/stages/sweep.py",
        "robots/urdf.py",
        "randomization/params.py",
    } <= sources
    assert not sources & sweep_cells.NOT_CELL_CODE and not any(s.startswith("reports/") for s in sources)
    robot_dir = tmp_path / "cartpole"
    shutil.copytree(sweep_cells.ROBOTS_DIR / "cartpole", robot_dir)
    config = tiny_sweep()
    mine = dataclasses.replace(config, experiment=dataclasses.replace(config.experiment, robot_dir=str(robot_dir)))
    before = sweep_cells.code_digest(mine)
    assert before == sweep_cells.code_digest(mine)
    urdf = robot_dir / "cartpole.urdf"
    urdf.write_text(urdf.read_text().replace("<robot", "<!-- an edit -->\n<robot", 1))
    assert sweep_cells.code_digest(mine) != before


def test_packed_files_stay_inside_the_cell(tmp_path):
    sweep_cells.unpack({"policy/a.bin": b"\x00\x01", "eval/b.json": b"{}"}, tmp_path / "cell")
    assert sweep_cells.pack(tmp_path / "cell") == {"eval/b.json": b"{}", "policy/a.bin": b"\x00\x01"}
    for name in ("../escape", "/abs/path"):
        with pytest.raises(ValueError, match="not a relative path"):
            sweep_cells.unpack({name: b""}, tmp_path / "cell")
