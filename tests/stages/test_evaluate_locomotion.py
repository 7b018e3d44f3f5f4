"""Evaluating a legged robot: per-episode metrics (falls, tracking errors, foot slip, energy) in
episodes.parquet and per domain in summary.json with CIs; ground-friction and roughness sweeps that
act on it (and payload, latency, motor strength); which sweep breaks the gait first. Fixed-base
evaluations keep the files they had (the cart-pole: no metric columns or entries; the ground sweeps
left out with a reason)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pandas as pd
import pytest
import torch

import pipeline.tasks
import robots
from pipeline.artifacts.evaluation import EPISODE_COLUMNS, read_episodes, read_evaluation_summary
from pipeline.env import TaskEnv
from pipeline.sim import JointState, make_simulator
from pipeline.stages import evaluate as evaluate_stage
from pipeline.stages.evaluate import evaluate, sweep_domains, sweep_exclusions
from pipeline.tasks.locomotion import EVALUATION_METRICS, MIN_DISTANCE_M, QuadrupedVelocity
from randomization import resolve
from randomization.profiles import LEGGED_ONLY_SWEEPS, PROFILES, ROBUSTNESS_GRID

METRICS = [m.name for m in EVALUATION_METRICS]


class _ShortWalk(QuadrupedVelocity):
    """One-second episodes; a third start tipped past the fall tilt (they fall at once), the others
    are thrown forward at 0.5 m/s (they travel)."""

    episode_length_s = 1.0

    def sample_start(self, n, rng):
        start, goal = super().sample_start(n, rng)
        if rng.uniform() < 0.35:
            base = dataclasses.replace(start.base, quat_wxyz=np.tile([np.cos(0.6), np.sin(0.6), 0.0, 0.0], (n, 1)))
        else:
            base = dataclasses.replace(start.base, lin_vel_w=np.tile([0.5, 0.0, 0.0], (n, 1)))
        return JointState(start.joint_pos, start.joint_vel, base), goal


@pytest.fixture(scope="module")
def go1_evaluated(tmp_path_factory):
    """(folder, summary) of a Go1 evaluation of a small random network under ``_ShortWalk``: 6 paired
    episodes in PyBullet and proxy-mild, every robustness sweep at 1 episode a point."""
    patch = pytest.MonkeyPatch()
    patch.setitem(pipeline.tasks.TASKS, "quadruped_velocity", _ShortWalk)
    try:
        task = _ShortWalk(robots.load("go1"))
        contract = task.contract()
        folder = tmp_path_factory.mktemp("go1") / "policy"
        folder.mkdir()
        torch.manual_seed(0)
        net = torch.nn.Sequential(torch.nn.Linear(contract.obs_dim, 16), torch.nn.Tanh(), torch.nn.Linear(16, 12))
        with torch.no_grad():
            net[2].weight.mul_(0.3)
        torch.jit.script(net).save(str(folder / "policy.pt"))
        contract.save(folder / "policy.json")
        out = folder.parent / "eval"
        summary = evaluate(
            folder, out, targets=("pybullet", "proxy-mild"), episodes=6, sweep_episodes=1, progress=False, workers=1
        )
    finally:
        patch.undo()
    return out, summary


def test_every_episode_has_the_metric_columns_with_finite_values(go1_evaluated):
    out, _ = go1_evaluated
    table = read_episodes(out)
    columns = [f"metric/{m}" for m in METRICS]
    assert set(columns) <= set(table.columns)
    for name in METRICS:
        values = table[f"metric/{name}"].to_numpy(dtype=float)
        if name == "energy_per_m_j_per_m":  # NaN exactly where an episode travelled too little
            short = table["metric/distance_m"].to_numpy() < MIN_DISTANCE_M
            assert np.isnan(values[short]).all() and np.isfinite(values[~short]).all() and (values[~short] > 0).all()
        else:
            assert np.isfinite(values).all() and (values >= 0).all(), name
    # Falls are the task's failures, episode by episode, in every domain.
    np.testing.assert_array_equal(table["metric/fell"].to_numpy(), (table["termination"] == "failure").to_numpy())
    source = table[table["domain"] == "mujoco"]
    assert 0 < source["metric/fell"].sum() < len(source)
    moved = ~source["metric/fell"].to_numpy()
    assert (source["metric/energy_j"].to_numpy()[moved] > 0).all()


def test_every_domain_summarises_the_metrics_with_cis_and_paired_differences(go1_evaluated):
    out, summary = go1_evaluated
    record = read_evaluation_summary(out)  # the typed reader takes the new keys
    assert set(record.metric_definitions) == set(METRICS)
    assert record.metric_definitions["energy_per_m_j_per_m"].unit == "J/m"
    assert record.metric_definitions["fell"].summary == "share"
    table = pd.read_parquet(out / "episodes.parquet")
    source = table[table["domain"] == "mujoco"]
    for name in METRICS:
        s = summary["source"]["metrics"][name]
        assert s["ci_low"] <= s["value"] <= s["ci_high"] and math.isfinite(s["value"]), name
    for target_name, target in summary["targets"].items():
        rows = table[table["domain"] == target_name]
        for name in METRICS:
            value, difference = target["metrics"][name]["value"], target["metrics"][name]["difference"]
            assert value["ci_low"] <= value["value"] <= value["ci_high"], (target_name, name)
            assert difference["ci_low"] <= difference["value"] <= difference["ci_high"], (target_name, name)
            assert difference["value"] == pytest.approx(value["value"] - summary["source"]["metrics"][name]["value"])
        falls = target["metrics"]["fell"]["value"]["value"] * target["episodes"]
        assert falls == pytest.approx(target["terminations"].get("failure", 0))
        energy = rows["metric/energy_j"].sum() / rows["metric/distance_m"].sum()
        assert target["metrics"]["energy_per_m_j_per_m"]["value"]["value"] == pytest.approx(energy)
        assert target["metrics"]["foot_slip_m"]["value"]["value"] == pytest.approx(rows["metric/foot_slip_m"].mean())
    assert summary["source"]["metrics"]["fell"]["value"] == pytest.approx(source["metric/fell"].mean())


def test_the_ground_sweeps_run_on_a_legged_robot_and_the_first_break_is_named(go1_evaluated):
    _, summary = go1_evaluated
    assert set(LEGGED_ONLY_SWEEPS) <= set(summary["robustness"])
    assert not summary.get("robustness_omitted")
    first = summary["first_break"]
    rescaled = {}
    for parameter, curve in summary["robustness"].items():
        s = curve["severities"]
        point = curve["breaking_point"]
        rescaled[parameter] = None if point is None else abs(point - s[0]) / abs(s[-1] - s[0])
        assert first["rescaled"][parameter] == pytest.approx(rescaled[parameter])
    broken = {p: r for p, r in rescaled.items() if r is not None}
    if broken:
        assert first["rescaled_severity"] == pytest.approx(min(broken.values()))
        assert broken[first["parameter"]] == min(broken.values())
        assert first["breaking_point"] == summary["robustness"][first["parameter"]]["breaking_point"]
        assert 0.0 <= first["first_share"] <= 1.0
    else:
        assert first["parameter"] is None
    assert list(first["rescaled"]) == sorted(
        first["rescaled"], key=lambda p: (first["rescaled"][p] is None, first["rescaled"][p] or 0)
    )


def _hard_steps(robot, profile, steps: int = 15) -> np.ndarray:
    """Base and joint trajectories of a Go1 in the proxy at ``profile``, under a fast sinusoidal
    command (a latency shifts it, a weak motor cannot follow it, a slippery or uneven ground moves the feet)."""
    task = QuadrupedVelocity(robot)
    env = TaskEnv(task, make_simulator("proxy", robot, 1, profile), resolve("none"), seed=0, loop=profile.loop)
    out = []
    for k in range(steps):
        action = np.sin(0.9 * k + np.arange(len(robot.actuated)))[None] * 1.0
        env.step(action)
        out.append(np.concatenate([env.state.base.pos_w[0], env.state.joint_pos[0]]))
    return np.array(out)


@pytest.mark.parametrize(
    "parameter",
    ["ground_friction_error", "ground_step_height_m", "payload_mass_fraction", "latency_steps", "torque_limit_scale"],
)
def test_each_legged_sweep_acts_on_the_go1(parameter):
    """The most severe point of each sweep moves the Go1 differently from nominal (a sweep that acted
    on nothing would draw a flat "robust" line)."""
    robot = robots.load("go1")
    assert parameter not in sweep_exclusions(robot, QuadrupedVelocity(robot).contract())
    points = [d for d in sweep_domains() if d.parameter == parameter]
    assert [d.severity for d in points] == list(ROBUSTNESS_GRID[parameter])
    nominal, severe = _hard_steps(robot, PROFILES["nominal"]), _hard_steps(robot, points[-1].profile)
    assert np.abs(severe - nominal).max() > 5e-3


def test_fixed_base_evaluations_keep_their_columns_and_omit_the_ground_sweeps_with_a_reason(evaluated):
    out, summary = evaluated
    assert list(pd.read_parquet(out / "episodes.parquet").columns) == list(EPISODE_COLUMNS)
    assert not any(k in summary for k in ("metric_definitions",))
    assert "metrics" not in summary["source"] and all("metrics" not in t for t in summary["targets"].values())
    for parameter in LEGGED_ONLY_SWEEPS:
        assert parameter not in summary["robustness"]
        assert "no feet on the ground" in summary["robustness_omitted"][parameter]
    assert summary["first_break"]["rescaled"].keys() == summary["robustness"].keys()


def test_the_cli_lines_name_the_first_break_and_the_metrics(go1_evaluated):
    from pipeline.cli import _first_break_line, _metrics_line

    _, summary = go1_evaluated
    line = _first_break_line(summary["first_break"])
    assert line.startswith("breaks first: ")
    if summary["first_break"]["parameter"]:
        assert summary["first_break"]["parameter"] in line and "of resamples" in line
    metrics_line = _metrics_line(summary["targets"]["pybullet"]["metrics"], summary["metric_definitions"])
    assert "fell" in metrics_line and "J/m" in metrics_line


def test_the_cart_pole_leaves_out_the_ground_sweeps_by_name():
    robot = robots.load("cartpole")
    omitted = sweep_exclusions(robot, pipeline.tasks.make_task("cartpole_swingup", robot).contract())
    assert set(LEGGED_ONLY_SWEEPS) <= set(omitted)
    assert {d.parameter for d in evaluate_stage.sweep_domains(omitted)}.isdisjoint(LEGGED_ONLY_SWEEPS)
