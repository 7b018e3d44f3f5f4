"""contract-check: the contract against the robot as MuJoCo, PyBullet and Pinocchio load it."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from pipeline.contract_check import mismatches
from pipeline.external_policy import CONTRACT_FILE
from tests.stages.test_external_policy import _edit, onnx_folder, panda_folder

REPO = Path(__file__).resolve().parents[2]


def _cli(*args) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "pipeline", *map(str, args)], capture_output=True, text=True, cwd=REPO, timeout=300
    )


def test_our_own_trained_policy_passes(policy_dir):
    result = _cli("contract-check", "--policy", policy_dir)
    assert result.returncode == 0, result.stderr
    assert "contract-check passed" in result.stdout
    header = result.stdout.splitlines()[0].split()
    assert header == ["quantity", "policy.json", "mujoco", "pybullet", "pinocchio"]


def test_a_contract_with_two_joints_swapped_is_caught(policy_dir, tmp_path):
    folder = onnx_folder(policy_dir, tmp_path / "ext")
    assert mismatches(folder) == []
    _edit(folder, 'names = ["slider", "hinge"]', 'names = ["hinge", "slider"]')
    result = _cli("contract-check", "--policy", folder)
    assert result.returncode == 1
    assert "mismatch: default_pose hinge: contract 0, mujoco 3.14159" in result.stderr
    assert "mismatch: default_pose slider: contract 3.14159" in result.stderr


def test_a_contract_with_kp_off_by_2x_is_caught(tmp_path):
    folder, _ = panda_folder(tmp_path / "p")
    assert mismatches(folder) == []
    _edit(folder, "kp = [200.0,", "kp = [400.0,")
    result = _cli("contract-check", "--policy", folder)
    assert result.returncode == 1
    lines = [line for line in result.stderr.splitlines() if line.startswith("mismatch:")]
    assert lines == ["mismatch: kp panda_joint1: contract 400, mujoco 200, pybullet 200, pinocchio 200"]


def test_evaluate_refuses_a_mismatching_contract_in_one_line(tmp_path):
    folder, _ = panda_folder(tmp_path / "p")
    _edit(folder, "decimation = 10", "decimation = 5")
    result = _cli("evaluate", "--policy", folder, "--out", tmp_path / "out", "--episodes", 1, "--no-sweeps")
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1 and "contract-check fails: decimation: contract 5, mujoco 10" in result.stderr
    assert not (tmp_path / "out").exists()


def test_evaluate_runs_a_user_policy_folder(tmp_path):
    folder, _ = panda_folder(tmp_path / "p")
    out = tmp_path / "out"
    result = _cli("evaluate", "--policy", folder, "--out", out, "--episodes", 2, "--no-sweeps", "--targets", "pybullet")
    assert result.returncode == 0, result.stderr
    assert (out / "episodes.parquet").is_file() and (folder / CONTRACT_FILE).is_file()
