"""Files from strangers: a policy folder or checkpoint that is malformed or hostile is one readable
line and exit code 2 (or a StageError), and nothing in it is ever unpickled into running code."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

from pipeline.artifacts import StageError
from pipeline.stages.train import train
from tests.support import REPO, tiny


class _Payload:
    """Unpickled, this makes the directory ``marker``: proof that a loader ran code from the file."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.mkdir, (self.marker,))


def _hostile(path, marker) -> None:
    """A file torch.save writes, as a stranger's checkpoint or 'policy' might be, carrying a payload."""
    torch.save({"actor_state_dict": _Payload(marker), "iter": 0}, path)


def _evaluate(policy, out):
    return subprocess.run(
        [sys.executable, "-m", "pipeline", "evaluate", "--policy", str(policy), "--out", str(out), "--no-sweeps"],
        capture_output=True,
        text=True,
        cwd=REPO,
    )


def _truncated(data: bytes) -> bytes:
    return data[: len(data) // 2]


def _random(_: bytes) -> bytes:
    return np.random.default_rng(0).bytes(4096)


BROKEN_FILES = {
    "truncated policy.pt": ("policy.pt", _truncated),
    "random bytes as policy.pt": ("policy.pt", _random),
    "empty policy.pt": ("policy.pt", lambda _: b""),
    "policy.json not JSON": ("policy.json", lambda _: b'{"version": 3, '),
    "policy.json a JSON list": ("policy.json", lambda _: b"[1, 2, 3]"),
    "policy.json with fields of the wrong type": (
        "policy.json",
        lambda data: data.replace(b'"joint_names": [', b'"joint_names": 7, "x": ['),
    ),
    "policy.json not UTF-8": ("policy.json", _random),
}


@pytest.mark.parametrize("case", BROKEN_FILES)
def test_a_malformed_policy_file_is_one_line_and_exit_2(case, policy_dir, tmp_path):
    name, corrupt = BROKEN_FILES[case]
    broken = tmp_path / "broken"
    shutil.copytree(policy_dir, broken)
    (broken / name).write_bytes(corrupt((broken / name).read_bytes()))
    result = _evaluate(broken, tmp_path / "out")
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and name in result.stderr, result.stderr
    assert not (tmp_path / "out").exists()


def test_a_pickle_posing_as_a_policy_runs_nothing(policy_dir, tmp_path):
    """policy.pt goes through torch.jit.load, whose unpickler takes TorchScript archives only."""
    broken = tmp_path / "broken"
    shutil.copytree(policy_dir, broken)
    _hostile(broken / "policy.pt", tmp_path / "ran")
    result = _evaluate(broken, tmp_path / "out")
    assert result.returncode == 2 and "Traceback" not in result.stderr and "policy.pt" in result.stderr
    assert not (tmp_path / "ran").exists()


def test_resume_from_a_hostile_checkpoint_runs_nothing(policy_dir, tmp_path):
    """rsl-rl's runner.load would unpickle this (torch.load weights_only=False) and run the payload."""
    run = tmp_path / "run"
    shutil.copytree(policy_dir, run)
    _hostile(run / "checkpoint.pt", tmp_path / "ran")
    with pytest.raises(StageError, match=r"--resume: .*checkpoint\.pt cannot be loaded"):
        train(tiny(iterations=1), run, resume=True, progress=False)
    assert not (tmp_path / "ran").exists()


def test_resume_from_a_truncated_checkpoint_is_a_stage_error(policy_dir, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(policy_dir, run)
    data = (run / "checkpoint.pt").read_bytes()
    (run / "checkpoint.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(StageError, match=r"checkpoint\.pt cannot be loaded"):
        train(tiny(iterations=1), run, resume=True, progress=False)
