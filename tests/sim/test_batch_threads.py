"""MuJoCo batch threads: a sweep worker's share of the cores reaches every simulator it builds
without changing a result."""

from __future__ import annotations

import numpy as np
import pytest

import pipeline.stages.sweep as sweep_stage
import robots
from pipeline.config import load_config
from pipeline.sim import make_simulator, set_batch_threads
from pipeline.stages.sweep import CellJob, grid
from tests.support import REPO


@pytest.fixture
def restore_threads():
    yield
    set_batch_threads(0)


def test_set_batch_threads_is_the_default_and_an_explicit_count_wins(restore_threads):
    robot = robots.load("cartpole")
    all_cores = make_simulator("mujoco", robot, 4).batch.nthread
    set_batch_threads(1)
    assert make_simulator("mujoco", robot, 4).batch.nthread == 1
    assert make_simulator("mujoco", robot, 4, threads=2).batch.nthread == 2
    set_batch_threads(0)
    assert make_simulator("mujoco", robot, 4).batch.nthread == all_cores


def test_the_same_steps_at_one_and_two_threads():
    robot = robots.load("panda")
    runs = []
    for threads in (1, 2):
        sim = make_simulator("mujoco", robot, 16, threads=threads)
        rng = np.random.default_rng(0)
        for _ in range(20):
            sim.step(rng.uniform(-1, 1, (16, len(robot.actuated))))
        runs.append(np.hstack([sim.state().joint_pos, sim.state().joint_vel]))
    np.testing.assert_array_equal(runs[0], runs[1])


@pytest.mark.parametrize(("workers", "threads"), [(1, 0), (2, 1)])
def test_process_pool_cells_get_their_share_of_the_cores(monkeypatch, workers, threads):
    """Two cells, two workers on two cores: one batch thread each (two 2-thread batches wait on
    each other's barriers); one worker keeps them all."""
    monkeypatch.setattr(sweep_stage.os, "cpu_count", lambda: 2)
    seen = []
    monkeypatch.setattr(sweep_stage, "run_jobs", lambda fn, calls, n: seen.extend(calls) or iter(()))
    config = load_config(REPO / "pipeline/configs/cartpole.toml")
    jobs = [CellJob(cell, "t", "i") for cell in grid(config)[:2]]
    list(sweep_stage._records(config, jobs, "process", None, workers))
    assert [call[-1] for call in seen] == [threads, threads]
