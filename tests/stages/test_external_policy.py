"""Bring your own policy: ONNX/TorchScript + contract.toml, the joint reordering, and the Isaac Lab import."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

import robots
from pipeline.external_policy import (
    CONTRACT_FILE,
    _per_term_columns,
    contract_of,
    import_isaaclab,
    read_contract,
)
from pipeline.policy_io import ContractError, ObsTerm, PolicyContract
from pipeline.rollout import run_episodes
from pipeline.sim import make_simulator
from pipeline.stages.evaluate import load_policy
from pipeline.tasks import make_task
from randomization.distributions import resolve

FIXTURES = Path(__file__).resolve().parent.parent / "fixtures"
PANDA_ORDER = (
    "panda_joint3",
    "panda_joint1",
    "panda_joint7",
    "panda_joint2",
    "panda_joint5",
    "panda_joint4",
    "panda_joint6",
)


def onnx_folder(policy_dir: Path, folder: Path, joint_order=None) -> Path:
    """Our policy's ONNX export with a contract.toml written for it: the external layout."""
    folder.mkdir()
    for f in policy_dir.glob("policy.onnx*"):
        shutil.copy(f, folder / f.name)
    contract = PolicyContract.load(policy_dir / "policy.json")
    (folder / CONTRACT_FILE).write_text(contract_of(contract, "policy.onnx", joint_order))
    return folder


def episodes(folder: Path, n: int = 4, backend: str = "mujoco") -> dict:
    policy, contract = load_policy(folder)
    robot = robots.load(contract.robot)
    sim = make_simulator(backend, robot, n)
    try:
        return run_episodes(make_task(contract.task, robot), sim, resolve("none"), 3, policy, record=True)
    finally:
        sim.close()


def test_an_onnx_export_through_its_contract_gives_our_episodes(policy_dir, tmp_path):
    """The done-when figure: ONNX + contract.toml (external path) vs TorchScript + policy.json (ours)."""
    ours = episodes(policy_dir)
    external = episodes(onnx_folder(policy_dir, tmp_path / "ext"))
    assert ours["actions"].shape == external["actions"].shape and ours["actions"].shape[0] >= 20
    assert np.abs(ours["actions"] - external["actions"]).max() < 1e-5
    np.testing.assert_allclose(ours["return"], external["return"], rtol=1e-4)
    np.testing.assert_array_equal(ours["length"], external["length"])


class Permuted(torch.nn.Module):
    """A network for another joint order: it takes and gives joints in ``order`` and inside runs
    ``net``, which takes and gives them in the robot's order."""

    def __init__(self, net: torch.nn.Module, inputs: list[int], outputs: list[int]):
        super().__init__()
        self.net = net
        self.register_buffer("inputs", torch.tensor(inputs))
        self.register_buffer("outputs", torch.tensor(outputs))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        canonical = torch.empty_like(obs)
        canonical[:, self.inputs] = obs
        return self.net(canonical)[:, self.outputs]


def panda_folder(folder: Path, joint_order=None, seed: int = 0) -> tuple[Path, torch.nn.Module]:
    """A random panda_reach network (TorchScript) in ``joint_order`` with its contract.toml."""
    task = make_task("panda_reach", robots.load("panda"))
    contract = task.contract()
    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(contract.obs_dim, 16), torch.nn.Tanh(), torch.nn.Linear(16, 7))
    order = joint_order or contract.joint_names
    index = [contract.joint_names.index(n) for n in order]
    inputs, start = [], 0  # network input column k holds canonical column inputs[k]
    for t in contract.observation:
        cols = index if t.name in ("joint_pos_rel", "joint_vel", "last_action") else range(t.size)
        inputs += [start + c for c in cols]
        start += t.size
    folder.mkdir()
    torch.jit.script(Permuted(net, inputs, index)).save(str(folder / "policy.pt"))
    (folder / CONTRACT_FILE).write_text(contract_of(contract, "policy.pt", order))
    return folder, net


def test_another_joint_order_is_mapped_by_name(tmp_path):
    """The same network trained on another joint order, with a contract saying so, acts the same
    step for step; the same network under a contract in the robot's order does not."""
    canonical, _ = panda_folder(tmp_path / "canonical")
    permuted, _ = panda_folder(tmp_path / "permuted", PANDA_ORDER)
    wrong = tmp_path / "wrong"
    shutil.copytree(permuted, wrong)
    shutil.copy(canonical / CONTRACT_FILE, wrong / CONTRACT_FILE)
    a, b, c = (episodes(f, n=2)["actions"][:20] for f in (canonical, permuted, wrong))
    assert np.abs(a - b).max() < 1e-6
    assert np.abs(a - c).max() > 1e-2
    assert read_contract(permuted).policy.action_order == (2, 0, 6, 1, 4, 3, 5)


def _edit(folder: Path, old: str, new: str) -> None:
    path = folder / CONTRACT_FILE
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1))


@pytest.mark.parametrize(
    "old, new, message",
    [
        ("[control]", "colour = 1\n[control]", "unknown key 'colour'"),
        ("decimation = 10", "decimation = 10\nsubsteps = 2", "control: unknown key 'substeps'"),
        ('name = "flange_pos"', 'name = "ee_quat"', "unknown term 'ee_quat' for task 'panda_reach'"),
        ('names = ["panda_joint1"', 'names = ["panda_joint9"', "joints.names: unknown joint 'panda_joint9'"),
        ('mapping = "pd_target"', 'mapping = "velocity"', "action.mapping: expected one of pd_target, torque"),
        ("history_length = 1", "history_length = 0", "history_length: expected a positive integer"),
    ],
)
def test_a_bad_contract_is_one_line_naming_the_problem(tmp_path, old, new, message):
    folder, _ = panda_folder(tmp_path / "p")
    _edit(folder, old, new)
    with pytest.raises(ContractError, match=message) as info:
        read_contract(folder)
    assert "\n" not in str(info.value) and str(folder / CONTRACT_FILE) in str(info.value)


def test_isaaclab_io_descriptors_import_into_a_contract(tmp_path):
    descriptors = FIXTURES / "panda_reach_IO_descriptors.yaml"
    folder, _ = panda_folder(tmp_path / "p")
    (folder / CONTRACT_FILE).write_text(import_isaaclab(descriptors, "panda", "panda_reach", "policy.pt"))
    ext = read_contract(folder)
    assert ext.joint_order == (
        "panda_joint1",
        "panda_joint2",
        "panda_joint3",
        "panda_joint4",
        "panda_joint5",
        "panda_joint6",
        "panda_joint7",
    )
    assert ext.action_joints == PANDA_ORDER and ext.policy.action_order == (2, 0, 6, 1, 4, 3, 5)
    assert ext.mapping == "pd_target" and ext.policy.action_scale == (0.5,) * 7
    assert [t.name for t in ext.policy.observation] == ["joint_pos_rel", "joint_vel", "target_pos", "last_action"]
    vel = ext.policy.observation[1]
    assert vel.scale == pytest.approx((0.1,) * 7) and vel.clip == (-100.0, 100.0)
    assert vel.order == tuple(robots.load("panda").joint_names.index(n) for n in PANDA_ORDER)
    assert ext.history_length == 2 and ext.history_layout == "per_term" and ext.input_dim == 2 * 24
    assert ext.kp == robots.load("panda").kp and ext.policy.timestep_s == 0.002 and ext.policy.decimation == 10


def test_an_isaaclab_term_without_a_counterpart_is_named(tmp_path):
    text = (FIXTURES / "panda_reach_IO_descriptors.yaml").read_text().replace("name: target_pos", "name: pose_command")
    (tmp_path / "io.yaml").write_text(text)
    with pytest.raises(ContractError, match="term 'pose_command' .* has no counterpart in the task"):
        import_isaaclab(tmp_path / "io.yaml", "panda", "panda_reach")


def test_the_per_term_history_is_isaaclabs_layout():
    terms = (ObsTerm("a", 2, (1.0, 1.0), (0.0, 0.0)), ObsTerm("b", 1, (1.0,), (0.0,)))
    stacked = np.array([[10, 11, 12, 20, 21, 22, 30, 31, 32]])  # 3 steps of [a0, a1, b], oldest first
    assert stacked[0, _per_term_columns(terms, 3)].tolist() == [10, 11, 20, 21, 30, 31, 12, 22, 32]


def test_our_own_contracts_stay_the_identity(policy_dir):
    contract = PolicyContract.load(policy_dir / "policy.json")
    assert contract.action_order == () and all(t.order == () for t in contract.observation)
    assert contract.to_json() == (policy_dir / "policy.json").read_text()
    assert "order" not in contract.to_json() and 'clip"' not in contract.to_json().replace("action_clip", "")
