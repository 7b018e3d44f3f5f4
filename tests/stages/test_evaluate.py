"""Evaluate stage: paired episodes across domains, the summary's gaps and CIs, and bad input."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from pipeline.policy_io import ContractError
from pipeline.stages import evaluate as evaluate_stage
from pipeline.stages.evaluate import DEFAULT_TARGETS, evaluate
from randomization.profiles import PROFILES, ROBUSTNESS_GRID


def test_outputs_cover_every_target_with_gaps_and_cis(evaluated):
    out, summary = evaluated
    table = pd.read_parquet(out / "episodes.parquet")
    expected = {
        "domain",
        "profile",
        "parameters",
        "seed",
        "return",
        "normalised_score",
        "success",
        "length",
        "termination",
        "torque_saturation",
        "action_smoothness",
    }
    assert expected <= set(table.columns)
    assert set(summary["targets"]) == set(DEFAULT_TARGETS)
    for name in ("pybullet", *(f"proxy-{p}" for p in PROFILES)):
        target = summary["targets"][name]
        assert target["episodes"] == 6
        for key in ("gap", "ratio", "mean_score"):
            assert target[key]["ci_low"] <= target[key]["value"] <= target[key]["ci_high"]
        assert set(target["success_drop"]) == {"source", "target", "drop"}
    assert (table.groupby("domain").size()[list(summary["targets"])] == 6).all()
    assert set(table["termination"]) <= {"success", "failure", "time_out", "diverged"}
    assert set(summary["robustness"]) == set(ROBUSTNESS_GRID) - set(summary.get("robustness_omitted", {}))
    for parameter, curve in summary["robustness"].items():
        assert (
            len(curve["mean_scores"]) == len(ROBUSTNESS_GRID[parameter])
            and "auc" in curve
            and "breaking_point" in curve
        )
    assert summary["replay_rms"]["proxy"] < 1e-6  # one action sequence, MuJoCo vs the nominal proxy
    assert json.loads((out / "summary.json").read_text()) == summary
    assert (out / "manifest.json").is_file()


def test_episodes_are_paired_and_the_nominal_proxy_matches_the_source(evaluated):
    """The nominal proxy reproduces MuJoCo episode by episode: to 1e-6 while no joint reaches a
    position limit, to 1e-3 where one does (MuJoCo's soft limit yields ~0.5 mm, the proxy's rigid
    one does not)."""
    import robots

    out, summary = evaluated
    table = pd.read_parquet(out / "episodes.parquet")
    source = table[table["domain"] == "mujoco"].sort_values("episode")["normalised_score"].to_numpy()
    proxy = table[table["domain"] == "proxy-nominal"].sort_values("episode")["normalised_score"].to_numpy()
    np.testing.assert_allclose(proxy, source, atol=1e-3)
    robot = robots.load(summary["robot"])
    lower, upper = robot.position_limits()
    trajectories = pd.read_parquet(out / "trajectories.parquet")
    recorded = trajectories[trajectories["domain"] == "mujoco"]
    for episode, rows in recorded.groupby("episode"):
        q = rows[[f"q/{j}" for j in robot.joint_names]].to_numpy()
        if np.all((q > lower + 0.01) & (q < upper - 0.01)):
            assert abs(proxy[episode] - source[episode]) < 1e-6, episode
    assert abs(summary["targets"]["proxy-nominal"]["gap"]["value"]) < 1e-3


def test_evaluation_is_deterministic_for_a_seed_and_worker_count_free(policy_dir, tmp_path):
    a = evaluate(
        policy_dir,
        tmp_path / "a",
        targets=["pybullet", "proxy-severe"],
        episodes=4,
        sweeps=False,
        progress=False,
        workers=1,
    )
    b = evaluate(
        policy_dir,
        tmp_path / "b",
        targets=["pybullet", "proxy-severe"],
        episodes=4,
        sweeps=False,
        progress=False,
        workers=2,
    )
    assert a["targets"] == b["targets"]
    pd.testing.assert_frame_equal(
        pd.read_parquet(tmp_path / "a" / "episodes.parquet"), pd.read_parquet(tmp_path / "b" / "episodes.parquet")
    )


def _cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "pipeline", "evaluate", *map(str, args)], capture_output=True, text=True
    )


def test_truncated_policy_is_exit_2_with_nothing_written(policy_dir, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(policy_dir, broken)
    data = (broken / "policy.pt").read_bytes()
    (broken / "policy.pt").write_bytes(data[: len(data) // 2])
    result = _cli("--policy", broken, "--out", tmp_path / "out", "--episodes", 2, "--no-sweeps")
    assert result.returncode == 2 and "policy.pt" in result.stderr and "Traceback" not in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()
    (broken / "policy.json").unlink()
    result = _cli("--policy", broken, "--out", tmp_path / "out", "--episodes", 2)
    assert result.returncode == 2 and "no such policy contract" in result.stderr


def test_contract_mismatch_is_refused_naming_it(policy_dir, tmp_path):
    broken = tmp_path / "mismatch"
    shutil.copytree(policy_dir, broken)
    contract = json.loads((broken / "policy.json").read_text())
    contract["joint_names"] = ["hinge", "slider"]
    (broken / "policy.json").write_text(json.dumps(contract))
    with pytest.raises(ContractError, match="policy joints \\['hinge', 'slider'\\] do not match"):
        evaluate(broken, tmp_path / "out", episodes=2, sweeps=False, progress=False)
    contract["joint_names"] = ["slider", "hinge"]
    contract["observation"][0]["size"] = 3
    contract["obs_dim"] = sum(t["size"] for t in contract["observation"])
    (broken / "policy.json").write_text(json.dumps(contract))
    with pytest.raises(ContractError, match="observation"):
        evaluate(broken, tmp_path / "out", episodes=2, sweeps=False, progress=False)


def test_interrupted_evaluation_leaves_nothing(policy_dir, tmp_path, monkeypatch):
    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(evaluate_stage, "_episode_rows", interrupt)
    with pytest.raises(KeyboardInterrupt):
        evaluate(
            policy_dir, tmp_path / "out", targets=["pybullet"], episodes=2, sweeps=False, progress=False, workers=1
        )
    assert list(tmp_path.iterdir()) == []


def test_evaluation_needs_no_rsl_rl(policy_dir, tmp_path):
    code = (
        "import sys; from pipeline.stages.evaluate import evaluate; "
        f"evaluate({str(policy_dir)!r}, {str(tmp_path / 'out')!r}, targets=['proxy-mild'], episodes=2, sweeps=False, progress=False, workers=1); "
        "assert 'rsl_rl' not in sys.modules, 'rsl_rl was imported'"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr


def test_unknown_target_is_a_clear_error(policy_dir, tmp_path):
    result = _cli("--policy", policy_dir, "--out", tmp_path / "out", "--targets", "gazebo")
    assert result.returncode == 2 and "unknown target 'gazebo'" in result.stderr


def test_trajectories_parity_and_urdf_travel_with_the_numbers(evaluated):
    out, summary = evaluated
    episodes = pd.read_parquet(out / "episodes.parquet")
    traj = pd.read_parquet(out / "trajectories.parquet")
    assert set(traj["domain"]) == {"mujoco", *summary["targets"]}
    assert {"q/slider", "q/hinge", "a/slider", "reward", "time_s"} <= set(traj.columns)
    lengths = traj.groupby(["domain", "episode"]).size()
    for (domain, episode), n in lengths.items():
        row = episodes[(episodes["domain"] == domain) & (episodes["episode"] == episode)]
        assert int(row["length"].iloc[0]) == n
        rewards = traj[(traj["domain"] == domain) & (traj["episode"] == episode)]["reward"].sum()
        assert rewards == pytest.approx(float(row["return"].iloc[0]), rel=1e-9, abs=1e-9)
    # Paired: the nominal proxy retraces the source episode step by step.
    source = traj[(traj["domain"] == "mujoco") & (traj["episode"] == 0)]
    proxy = traj[(traj["domain"] == "proxy-nominal") & (traj["episode"] == 0)]
    assert abs(source["q/hinge"].to_numpy() - proxy["q/hinge"].to_numpy()).max() < 1e-6
    parity = json.loads((out / "parity.json").read_text())
    assert parity["robot"] == "cartpole" and parity["passed"] and summary["parity_passed"]
    assert "<robot" in (out / "robot.urdf").read_text()


def _failing_parity(robot, *args, **kwargs):
    from pipeline.sim.parity import ParityRow

    return [ParityRow("nominal", "accel", ("mujoco", "pinocchio"), error=0.3, tolerance=1e-6)]


def test_a_failed_parity_refuses_the_evaluation(policy_dir, tmp_path, monkeypatch, capsys):
    """Before: evaluate wrote parity.json but reported gaps when parity failed. Now it refuses in
    one line (exit 2) and writes nothing, unless --allow-parity-failure."""
    from pipeline.cli import main

    monkeypatch.setattr(evaluate_stage, "run_parity", _failing_parity)
    code = main(["evaluate", "--policy", str(policy_dir), "--out", str(tmp_path / "out"), "--episodes", "2"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "parity fails" in err[0] and "mujoco-pinocchio" in err[0]
    assert not (tmp_path / "out").exists()


def test_an_allowed_parity_failure_is_recorded(policy_dir, tmp_path, monkeypatch):
    monkeypatch.setattr(evaluate_stage, "run_parity", _failing_parity)
    summary = evaluate(
        policy_dir,
        tmp_path / "out",
        targets=["pybullet"],
        episodes=2,
        sweeps=False,
        progress=False,
        workers=1,
        allow_parity_failure=True,
    )
    assert summary["parity_override"] is True and summary["parity_passed"] is False
    written = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert written["parity_override"] is True


def test_sweeps_that_cannot_act_are_left_out_and_said_so(evaluated):
    """Before: pd_gain_error drew a flat "robust" line for the torque-driven cart-pole. Now such a
    sweep is not run, and the summary says why."""
    _, summary = evaluated
    assert "pd_gain_error" not in summary["robustness"]
    assert "torque-driven" in summary["robustness_omitted"]["pd_gain_error"]
    assert set(summary["robustness"]) == set(ROBUSTNESS_GRID) - set(summary["robustness_omitted"])


def test_the_training_randomization_reads_both_config_forms(policy_dir, tmp_path):
    """config.json holds the resolved ranges now; a policy trained before holds preset + ranges."""
    from randomization import resolve

    resolved = evaluate_stage.training_randomization(policy_dir)
    assert resolved == json_config_randomization(policy_dir)
    old = tmp_path / "old"
    shutil.copytree(policy_dir, old)
    config = json.loads((old / "config.json").read_text())
    config["randomization"] = {"preset": "low", "ranges": {"link_mass_scale": [0.5, 1.5]}}
    (old / "config.json").write_text(json.dumps(config))
    assert evaluate_stage.training_randomization(old) == resolve("low", {"link_mass_scale": [0.5, 1.5]})


def json_config_randomization(policy_dir):
    from randomization import DomainRandomization

    return DomainRandomization.from_dict(json.loads((policy_dir / "config.json").read_text())["randomization"])
