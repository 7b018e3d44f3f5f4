"""Policies with memory (issue 18): ``[policy] memory`` / ``train --memory``, the stacked history and
the recurrent state in training, the contract and the exports, the evaluator driving them in every
backend, refusal of a policy whose memory does not match its contract, and "none" unchanged."""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import shutil
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
import torch

import robots
from pipeline.config import ConfigError, load_config, with_memory
from pipeline.env import TaskEnv
from pipeline.policy_io import (
    ContractError,
    Memory,
    MemoryPolicy,
    ObservationHistory,
    PolicyContract,
    load_onnx,
    load_torchscript,
    reset_memory,
)
from pipeline.rollout import run_episodes
from pipeline.sim import make_simulator
from pipeline.stages.evaluate import evaluate
from pipeline.stages.train import train
from pipeline.tasks import make_task
from pipeline.train.rsl_rl_adapter import RslRlVecEnv, runner_config
from randomization import resolve
from tests.support import CONFIGS, tiny

NONE = resolve("none")
MEMORY_POLICIES = ("history-8", "gru")


def _tiny(memory: str, iterations: int = 2):
    return with_memory(tiny(iterations=iterations), memory)


@pytest.fixture(scope="module")
def memory_policies(tmp_path_factory):
    """{spec: folder} of a history-8 and a GRU cart-pole policy after 2 tiny PPO iterations."""
    root = tmp_path_factory.mktemp("memory")
    return {spec: _trained(spec, root / spec) for spec in MEMORY_POLICIES}


def _trained(spec, out):
    train(_tiny(spec), out, progress=False)
    return out


def _cartpole(n: int, backend: str = "mujoco"):
    robot = robots.load("cartpole")
    return make_task("cartpole_swingup", robot), make_simulator(backend, robot, n)


def _loaded(folder):
    contract = PolicyContract.load(folder / "policy.json")
    return load_torchscript(folder / "policy.pt", contract), contract


# --- config and command line


@pytest.mark.parametrize("bad", ["histroy-8", "history-1", "history-08", "history-", "gru2", "LSTM", 8])
def test_a_bad_memory_is_one_readable_config_error(bad, tmp_path):
    text = (CONFIGS / "cartpole.toml").read_text().replace("[policy]\n", f"[policy]\nmemory = {json.dumps(bad)}\n")
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as error:
        load_config(path)
    message = str(error.value)
    assert "policy.memory" in message and "\n" not in message
    assert "expected" in message and ("history-K" in message or "string" in message)


def test_memory_specs_parse_to_what_they_name():
    assert Memory.parse("none") == Memory()
    assert Memory.parse("history-8") == Memory("history", 8)
    assert Memory.parse("gru", 32, 2) == Memory("gru", 1, 2, 32)
    assert Memory.parse("lstm").state_names == ("h", "c") and Memory.parse("lstm").state_shape(5) == (1, 5, 64)
    for spec in ("none", "history-3", "gru", "lstm"):
        assert Memory.parse(spec).spec == spec


def _tiny_toml(tmp_path):
    text = (CONFIGS / "cartpole.toml").read_text()
    text = text.replace("num_envs = 512", "num_envs = 32").replace("num_steps_per_env = 32", "num_steps_per_env = 8")
    text = text.replace("iterations = 150", "iterations = 1").replace("eval_episodes = 100", "eval_episodes = 4")
    text = text.replace("eval_interval = 10", "eval_interval = 0").replace("stop_at_threshold = true\n", "")
    path = tmp_path / "tiny.toml"
    path.write_text(text)
    return path


def _pipeline(*args):
    return subprocess.run([sys.executable, "-m", "pipeline", *map(str, args)], capture_output=True, text=True)


def test_train_memory_overrides_the_config_and_a_bad_one_is_exit_2(tmp_path):
    config = _tiny_toml(tmp_path)
    result = _pipeline("train", "--config", config, "--out", tmp_path / "bad", "--memory", "history-x")
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert (
        result.stderr.strip().startswith("error: --memory: expected") and len(result.stderr.strip().splitlines()) == 1
    )
    assert not (tmp_path / "bad").exists()
    result = _pipeline("train", "--config", config, "--out", tmp_path / "h4", "--memory", "history-4")
    assert result.returncode == 0, result.stderr
    assert PolicyContract.load(tmp_path / "h4" / "policy.json").memory == Memory("history", 4)
    assert json.loads((tmp_path / "h4" / "config.json").read_text())["policy"]["memory"] == "history-4"


# --- "none" is today's pipeline


def test_none_builds_todays_runner_and_observations():
    """Memory "none" is the pipeline before memory existed: the same rsl-rl config, the actor's
    observation unstacked. Catches a default that changes the committed baselines' training."""
    config = tiny()
    assert config.policy.memory == "none"
    p, ppo = config.policy, config.ppo
    assert runner_config(config) == {
        "num_steps_per_env": ppo.num_steps_per_env,
        "save_interval": config.train.save_interval,
        "obs_groups": {"actor": ["policy"], "critic": ["critic"]},
        "algorithm": {
            "class_name": "PPO",
            "num_learning_epochs": ppo.num_learning_epochs,
            "num_mini_batches": ppo.num_mini_batches,
            "learning_rate": ppo.learning_rate,
            "schedule": "adaptive",
            "desired_kl": ppo.desired_kl,
            "gamma": ppo.gamma,
            "lam": ppo.lam,
            "entropy_coef": ppo.entropy_coef,
            "clip_param": ppo.clip_param,
            "max_grad_norm": ppo.max_grad_norm,
            "value_loss_coef": 1.0,
            "use_clipped_value_loss": True,
        },
        "actor": {
            "class_name": "MLPModel",
            "hidden_dims": list(p.actor_hidden_dims),
            "activation": p.activation,
            "obs_normalization": True,
            "distribution_cfg": {"class_name": "GaussianDistribution", "init_std": p.init_std, "std_type": "scalar"},
        },
        "critic": {
            "class_name": "MLPModel",
            "hidden_dims": list(p.critic_hidden_dims),
            "activation": p.activation,
            "obs_normalization": True,
        },
    }
    task, sim = _cartpole(4)
    env = TaskEnv(task, sim, NONE, seed=0)
    venv = RslRlVecEnv(env)
    assert venv.history is None
    np.testing.assert_array_equal(venv.get_observations()["policy"].numpy(), env.observe()[0].astype(np.float32))


def test_a_none_policy_contract_reads_and_writes_the_keys_of_before(policy_dir):
    """A memoryless policy.json is contract version 2 with exactly the keys it had before memory
    existed (older readers and committed policies keep working), and reads back memoryless."""
    data = json.loads((policy_dir / "policy.json").read_text())
    assert data["version"] == 2 and "memory" not in data
    assert set(data) == {
        "robot",
        "task",
        "joint_names",
        "actuated",
        "actuator_kind",
        "timestep_s",
        "decimation",
        "episode_steps",
        "default_pose",
        "observation",
        "action_scale",
        "action_offset",
        "action_clip",
        "target_limits",
        "version",
        "obs_dim",
    }
    contract = PolicyContract.load(policy_dir / "policy.json")
    assert contract.memory == Memory() and contract.input_dim == contract.obs_dim
    assert contract.to_json() == (policy_dir / "policy.json").read_text()
    policy = load_torchscript(policy_dir / "policy.pt", contract)
    assert not isinstance(policy, MemoryPolicy) and policy(np.zeros((3, contract.obs_dim))).shape == (3, 1)


# --- the history and its reset rule


def test_the_history_is_oldest_first_padded_with_the_first_observation_and_reset_per_environment():
    history = ObservationHistory(3)
    obs = [np.array([[10.0 * t + i, -(10.0 * t + i)] for i in range(3)]) for t in range(4)]
    np.testing.assert_array_equal(history.push(obs[0])[1], [1, -1, 1, -1, 1, -1])  # K copies of the first
    np.testing.assert_array_equal(history.push(obs[1])[1], [1, -1, 1, -1, 11, -11])
    history.reset(np.array([1]))
    stacked = history.push(obs[2])
    np.testing.assert_array_equal(stacked[1], [21, -21] * 3)  # env 1 starts afresh: nothing of before
    np.testing.assert_array_equal(stacked[0], [0, 0, 10, -10, 20, -20])  # the others shift on, untouched
    np.testing.assert_array_equal(stacked[2], [2, -2, 12, -12, 22, -22])
    with pytest.raises(ValueError, match="reset it"):
        history.push(obs[3][:2])
    history.reset()
    assert history.push(obs[3][:2]).shape == (2, 6)


def test_training_stacks_the_history_and_resets_it_when_an_environment_resets():
    """rsl-rl sees the last K observations; an environment that times out starts its next episode
    with K copies of that episode's first observation, and the others' histories shift on."""
    task, sim = _cartpole(3)
    env = TaskEnv(task, sim, NONE, seed=0)
    venv = RslRlVecEnv(env, memory=Memory.parse("history-4"))
    dim = env.contract.obs_dim
    first = venv.get_observations()["policy"].numpy().reshape(3, 4, dim)
    np.testing.assert_array_equal(first, np.repeat(env.observe()[0][:, None].astype(np.float32), 4, axis=1))
    obs, _, _, _ = venv.step(torch.zeros(3, 1))
    before = obs["policy"].numpy().reshape(3, 4, dim)
    env.step_count[0] = task.episode_steps - 1  # env 0's episode times out at the next step
    obs, _, dones, extras = venv.step(torch.full((3, 1), 0.5))
    assert dones.tolist() == [1, 0, 0] and extras["time_outs"].tolist() == [1.0, 0.0, 0.0]
    after = obs["policy"].numpy().reshape(3, 4, dim)
    np.testing.assert_array_equal(after[0], np.repeat(after[0, -1:], 4, axis=0))
    assert not np.any(np.all(after[0] == before[0, -1], axis=1))  # nothing of the episode before
    np.testing.assert_array_equal(after[1:, :-1], before[1:, 1:])
    assert obs["critic"].shape[1] > dim  # the critic's privileged group
    assert runner_config(_tiny("history-4"))["obs_groups"] == {"actor": ["policy"], "critic": ["policy", "critic"]}


def test_rsl_rl_resets_the_recurrent_state_of_the_environments_that_reset():
    """The GRU actor-critic is rsl-rl's RNNModel; after a step in which environment 0 timed out,
    its hidden state (actor and critic) is zero and the others' are untouched."""
    from rsl_rl.runners import OnPolicyRunner

    config = _tiny("gru")
    cfg = runner_config(config)
    assert cfg["actor"]["class_name"] == cfg["critic"]["class_name"] == "RNNModel"
    assert (cfg["actor"]["rnn_type"], cfg["actor"]["rnn_hidden_dim"], cfg["actor"]["rnn_num_layers"]) == ("gru", 64, 1)
    task, sim = _cartpole(3)
    venv = RslRlVecEnv(TaskEnv(task, sim, NONE, seed=0))
    with contextlib.redirect_stdout(io.StringIO()):
        runner = OnPolicyRunner(venv, cfg, log_dir=None, device="cpu")
    alg, obs = runner.alg, venv.get_observations()
    with torch.inference_mode():
        for step in range(3):
            if step == 2:
                venv.env.step_count[0] = task.episode_steps - 1
            actions = alg.act(obs)
            obs, rewards, dones, extras = venv.step(actions)
            held = [m.get_hidden_state().clone() for m in (alg.actor, alg.critic)]
            alg.process_env_step(obs, rewards, dones, extras)
        assert dones.tolist() == [1, 0, 0]
        for model, before in zip((alg.actor, alg.critic), held, strict=True):
            state = model.get_hidden_state()
            assert torch.all(state[:, 0] == 0) and torch.all(before[:, 0] != 0)
            torch.testing.assert_close(state[:, 1:], before[:, 1:], rtol=0, atol=0)


@pytest.mark.parametrize("spec", MEMORY_POLICIES)
def test_resetting_one_environment_forgets_it_alone(memory_policies, spec):
    """An exported policy driven through policy_io: after reset(env 2), env 2 acts as a fresh
    policy would on the same observation, and every other environment as if nothing happened."""
    policy, contract = _loaded(memory_policies[spec])
    reference, _ = _loaded(memory_policies[spec])
    fresh, _ = _loaded(memory_policies[spec])
    rng = np.random.default_rng(0)
    for _ in range(5):
        obs = rng.normal(size=(4, contract.obs_dim))
        np.testing.assert_array_equal(policy(obs), reference(obs))
    reset_memory(policy, np.array([2]))
    obs = rng.normal(size=(4, contract.obs_dim))
    acted, continued, started = policy(obs), reference(obs), fresh(obs)
    np.testing.assert_array_equal(acted[2], started[2])
    np.testing.assert_array_equal(np.delete(acted, 2, axis=0), np.delete(continued, 2, axis=0))
    assert acted[2, 0] != continued[2, 0]  # the memory did matter


class _SpyPolicy:
    """A memory policy that records its resets (step count, ids) and pushes env 0 off the rail."""

    def __init__(self):
        self.calls, self.resets = 0, []

    def reset(self, ids=None):
        self.resets.append((self.calls, None if ids is None else sorted(int(i) for i in ids)))

    def __call__(self, obs):
        self.calls += 1
        action = np.zeros((obs.shape[0], 1))
        action[0] = 1.0
        return action


@pytest.mark.parametrize("backend", ["mujoco", "pybullet", "proxy"])
def test_the_evaluator_resets_memory_at_every_episode_boundary_in_every_backend(backend):
    task, sim = _cartpole(3, backend)
    spy = _SpyPolicy()
    try:
        out = run_episodes(task, sim, NONE, 0, spy)
    finally:
        sim.close()
    assert spy.resets[0] == (0, None)  # a new batch: all forgotten before the first step
    length = out["length"]
    assert length[0] < task.episode_steps and list(length[1:]) == [task.episode_steps] * 2
    for env in range(3):
        first = next(calls for calls, ids in spy.resets[1:] if env in ids)
        assert first == length[env], (env, spy.resets)


# --- exports, contract, evaluation


def test_the_contract_records_the_memory_and_round_trips(memory_policies):
    history = json.loads((memory_policies["history-8"] / "policy.json").read_text())
    assert history["version"] == 3 and history["obs_dim"] == 6
    assert history["memory"] == {
        "kind": "history",
        "input_dim": 48,
        "length": 8,
        "order": "oldest_first",
        "padding": "repeat_first",
        "reset": "episode_start",
    }
    gru = json.loads((memory_policies["gru"] / "policy.json").read_text())
    assert gru["memory"] == {
        "kind": "gru",
        "input_dim": 6,
        "layers": 1,
        "hidden_size": 64,
        "state": ["h"],
        "state_shape": [1, None, 64],
        "initial_state": "zeros",
        "reset": "episode_start",
    }
    for folder in memory_policies.values():
        contract = PolicyContract.load(folder / "policy.json")
        assert PolicyContract.from_json(contract.to_json()) == contract
        task_contract = make_task("cartpole_swingup", robots.load("cartpole")).contract()
        assert dataclasses.replace(contract, memory=Memory()) == task_contract


def test_the_exports_carry_the_memory_in_their_signatures(memory_policies):
    history = torch.jit.load(str(memory_policies["history-8"] / "policy.pt"))
    assert history(torch.zeros(5, 48)).shape == (5, 1)
    gru = torch.jit.load(str(memory_policies["gru"] / "policy.pt"))
    actions, h = gru(torch.zeros(5, 6), torch.zeros(1, 5, 64))
    assert actions.shape == (5, 1) and h.shape == (1, 5, 64) and torch.any(h != 0)
    import onnxruntime as ort

    session = ort.InferenceSession(str(memory_policies["gru"] / "policy.onnx"))
    assert [(i.name, i.shape) for i in session.get_inputs()] == [("obs", ["N", 6]), ("h_in", [1, "N", 64])]
    assert [o.name for o in session.get_outputs()] == ["actions", "h_out"]


@pytest.mark.parametrize("spec", MEMORY_POLICIES)
def test_same_seed_gives_bit_identical_weights(memory_policies, spec, tmp_path):
    train(_tiny(spec), tmp_path / "again", progress=False)
    a = torch.load(memory_policies[spec] / "checkpoint.pt", weights_only=False)
    b = torch.load(tmp_path / "again" / "checkpoint.pt", weights_only=False)
    for key in ("actor_state_dict", "critic_state_dict"):
        assert a[key].keys() == b[key].keys() and all(torch.equal(a[key][k], b[key][k]) for k in a[key])
    assert (memory_policies[spec] / "policy.json").read_bytes() == (tmp_path / "again" / "policy.json").read_bytes()


class _Tee:
    """Drives the TorchScript policy and, on the same observations and resets, the ONNX one."""

    def __init__(self, first, second):
        self.first, self.second, self.max_diff, self.steps = first, second, 0.0, 0

    def reset(self, ids=None):
        reset_memory(self.first, ids)
        reset_memory(self.second, ids)

    def __call__(self, obs):
        a, b = self.first(obs), self.second(obs)
        self.max_diff, self.steps = max(self.max_diff, float(np.abs(a - b).max())), self.steps + 1
        return a


@pytest.mark.parametrize("spec", ["none", *MEMORY_POLICIES])
def test_onnx_and_torchscript_give_the_same_actions_over_an_episode(memory_policies, policy_dir, spec):
    folder = policy_dir if spec == "none" else memory_policies[spec]
    contract = PolicyContract.load(folder / "policy.json")
    tee = _Tee(load_torchscript(folder / "policy.pt", contract), load_onnx(folder / "policy.onnx", contract))
    task, sim = _cartpole(4)
    out = run_episodes(task, sim, NONE, 0, tee)
    assert tee.steps == out["length"].max() >= 20 and tee.max_diff < 1e-5  # until every first episode ended


def _hand_driven_returns(folder, n: int, seed: int, wrong_start: bool = False) -> np.ndarray:
    """First-episode returns in nominal MuJoCo, the network driven by hand from policy.json's
    memory rule alone (an independent reading of the contract, not policy_io's); ``wrong_start``
    breaks the rule at episode start (zero padding, a non-zero initial state), as a control."""
    memory = json.loads((folder / "policy.json").read_text())["memory"]
    model = torch.jit.load(str(folder / "policy.pt"))
    task, sim = _cartpole(n)
    env = TaskEnv(task, sim, NONE, seed)
    obs, _ = env.observe()
    frames = [[row] * memory.get("length", 1) for row in obs]
    h = torch.zeros(memory.get("layers", 0), n, memory.get("hidden_size", 0))
    if wrong_start:
        frames = [[np.zeros_like(row)] * (len(f) - 1) + [row] for f, row in zip(frames, obs, strict=True)]
        h += 0.5
    returns = np.full(n, np.nan)
    for _ in range(task.episode_steps):
        with torch.inference_mode():
            if memory["kind"] == "history":
                stacked = np.stack([np.concatenate(f[-memory["length"] :]) for f in frames])
                actions = model(torch.as_tensor(stacked, dtype=torch.float32))
            else:
                actions, h = model(torch.as_tensor(obs, dtype=torch.float32), h)
        result = env.step(np.clip(actions.numpy().astype(np.float64), -1, 1))
        ended = result.episodes["env"]
        first = np.isnan(returns[ended])
        returns[ended[first]] = result.episodes["return"][first]
        if not np.isnan(returns).any():
            break
        obs = result.obs
        for i in range(n):
            frames[i] = [obs[i]] * len(frames[i]) if i in ended else [*frames[i][1:], obs[i]]
        h = h.clone()  # an inference tensor: writable only as a copy
        h[:, ended] = 0.0
    return returns


@pytest.mark.parametrize("spec", MEMORY_POLICIES)
def test_memory_policies_evaluate_in_every_backend_from_their_folder(memory_policies, spec, tmp_path):
    """The evaluate stage, from a copy of the folder: every backend runs, the nominal proxy pairs
    with the source episode by episode (memory carried over from one domain to the next, in one
    worker, would break that), the episodes do not depend on the worker count, and the source
    episodes are those of a hand-written driver of the contract's memory rule."""
    folder = tmp_path / "policy"
    shutil.copytree(memory_policies[spec], folder)
    targets = ["pybullet", "proxy-nominal", "proxy-severe"]
    summary = evaluate(folder, tmp_path / "eval", targets=targets, episodes=4, sweeps=False, progress=False, workers=1)
    assert set(summary["targets"]) == set(targets) and all(t["episodes"] == 4 for t in summary["targets"].values())
    table = pd.read_parquet(tmp_path / "eval" / "episodes.parquet")
    by_domain = {d: rows.sort_values("episode") for d, rows in table.groupby("domain")}
    np.testing.assert_allclose(
        by_domain["proxy-nominal"]["return"].to_numpy(), by_domain["mujoco"]["return"].to_numpy(), atol=1e-6
    )
    evaluate(folder, tmp_path / "eval2", targets=targets, episodes=4, sweeps=False, progress=False, workers=2)
    pd.testing.assert_frame_equal(table, pd.read_parquet(tmp_path / "eval2" / "episodes.parquet"))  # where it ran
    source = by_domain["mujoco"]["return"].to_numpy()
    np.testing.assert_allclose(source, _hand_driven_returns(folder, 4, 0), rtol=0, atol=1e-9)
    assert np.abs(source - _hand_driven_returns(folder, 4, 0, wrong_start=True)).max() > 1e-6  # the rule matters


def test_evaluating_a_memory_policy_needs_no_rsl_rl(memory_policies, tmp_path):
    code = (
        "import sys; from pipeline.stages.evaluate import evaluate; "
        f"evaluate({str(memory_policies['gru'])!r}, {str(tmp_path / 'out')!r}, targets=['pybullet'], episodes=2, "
        "sweeps=False, progress=False, workers=1); assert 'rsl_rl' not in sys.modules, 'rsl_rl was imported'"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr


# --- mismatches are refused by name


def _swap(tmp_path, contract_from, network_from, name="mismatch"):
    folder = tmp_path / name
    shutil.copytree(contract_from, folder)
    shutil.copyfile(network_from / "policy.pt", folder / "policy.pt")
    return folder


def test_a_network_that_does_not_match_its_memory_is_refused_naming_the_mismatch(memory_policies, policy_dir, tmp_path):
    history, gru = memory_policies["history-8"], memory_policies["gru"]
    cases = [
        (_swap(tmp_path, history, policy_dir, "h-mlp"), r"does not take 48 inputs \(8 stacked observations of 6\)"),
        (
            _swap(tmp_path, gru, policy_dir, "gru-mlp"),
            r"takes 1 input\(s\) \(x\), its contract's memory 'gru' drives 2 \(obs, h\)",
        ),
        (
            _swap(tmp_path, policy_dir, gru, "mlp-gru"),
            r"takes 2 input\(s\) \(obs, h\), its contract's memory 'none' drives 1",
        ),
        (_swap(tmp_path, policy_dir, history, "mlp-h"), r"does not take 6 observations"),
    ]
    for folder, message in cases:
        with pytest.raises(ContractError, match=message):
            evaluate(folder, tmp_path / "out", episodes=2, sweeps=False, progress=False)
    wider = tmp_path / "wider"
    shutil.copytree(gru, wider)
    data = json.loads((wider / "policy.json").read_text())
    data["memory"] |= {"hidden_size": 32, "state_shape": [1, None, 32]}
    (wider / "policy.json").write_text(json.dumps(data))
    with pytest.raises(ContractError, match=r"does not take 6 observations and state h \(1, 1, 32\)"):
        evaluate(wider, tmp_path / "out", episodes=2, sweeps=False, progress=False)
    assert not (tmp_path / "out").exists()
    result = _pipeline("evaluate", "--policy", cases[1][0], "--out", tmp_path / "out", "--no-sweeps")
    assert result.returncode == 2 and "memory 'gru'" in result.stderr and "Traceback" not in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d["memory"].update(padding="zeros"), "memory.padding: 'zeros' does not match"),
        (lambda d: d["memory"].update(reset="never"), "memory.reset"),
        (lambda d: d["memory"].update(length=4), "memory.input_dim: 48 does not match memory 'history-4'"),
        (lambda d: d["memory"].update(kind="transformer"), "memory.kind: expected one of"),
        (lambda d: d["memory"].update(extra=1), "memory.extra: unknown key"),
        (lambda d: d.pop("memory"), "a version 3 contract needs a memory key"),
        (lambda d: d.update(version=2), "a version 2 contract has no memory key"),
        (lambda d: d.update(version=4), "version 4, this pipeline reads versions 2 and 3"),
    ],
)
def test_a_malformed_memory_contract_is_one_line_naming_the_key(memory_policies, tmp_path, edit, message):
    data = json.loads((memory_policies["history-8"] / "policy.json").read_text())
    edit(data)
    path = tmp_path / "policy.json"
    path.write_text(json.dumps(data))
    with pytest.raises(ContractError, match=message) as error:
        PolicyContract.load(path)
    assert "\n" not in str(error.value)


def test_resuming_with_another_memory_is_refused(memory_policies):
    from pipeline.artifacts import StageError

    with pytest.raises(StageError, match="memory 'history-8', the config asks for 'gru'"):
        train(_tiny("gru"), memory_policies["history-8"], iterations=1, resume=True, progress=False)


def test_memory_policy_state_follows_the_batch(memory_policies):
    """A new batch (reset with no ids) may have another size; a call of another size without it is an error."""
    policy, contract = _loaded(memory_policies["gru"])
    policy(np.zeros((3, contract.obs_dim)))
    with pytest.raises(ValueError, match="reset it"):
        policy(np.zeros((2, contract.obs_dim)))
    reset_memory(policy)
    assert policy(np.zeros((2, contract.obs_dim))).shape == (2, 1)
