"""Train stage: the rsl-rl adapter contract, exports, the contract file, DR resampling,
determinism and refusal of bad configs."""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
import torch

import robots
from pipeline.config import ConfigError, load_config
from pipeline.env import TaskEnv
from pipeline.policy_io import ContractError, PolicyContract
from pipeline.sim import JointState, make_simulator
from pipeline.sim.kinematics import PointKinematics
from pipeline.stages.train import train
from pipeline.tasks import TASKS, make_task
from pipeline.tasks.base import StepContext
from pipeline.train.rsl_rl_adapter import RslRlVecEnv, runner_config
from randomization import ParamError
from randomization.distributions import PRESETS, DomainRandomization, resolve
from tests.support import CONFIGS, FIXED_BASE_ROBOTS, tiny


def _runner(config):
    from rsl_rl.runners import OnPolicyRunner

    robot = robots.load(config.experiment.robot)
    task = make_task(config.experiment.task, robot)
    env = TaskEnv(task, make_simulator("mujoco", robot, config.env.num_envs), resolve("low"), seed=0)
    venv = RslRlVecEnv(env)
    with contextlib.redirect_stdout(io.StringIO()):
        runner = OnPolicyRunner(venv, runner_config(config), log_dir=None, device="cpu")
    return venv, runner


# The legged robots' task (quadruped velocity tracking) is a later issue's; these are the robots with one.
@pytest.mark.parametrize("name", FIXED_BASE_ROBOTS)
def test_adapter_meets_the_rsl_rl_contract(name):
    config = tiny(name)
    venv, runner = _runner(config)
    obs = venv.get_observations()
    assert obs.batch_size == torch.Size([32]) and set(obs.keys()) == {"policy", "critic"}
    assert obs["policy"].shape == (32, venv.env.contract.obs_dim) and obs["critic"].shape[1] > obs["policy"].shape[1]
    _, rewards, dones, extras = venv.step(torch.zeros(32, venv.num_actions))
    assert rewards.shape == (32,) and dones.shape == (32,) and extras["time_outs"].shape == (32,)
    before = [p.detach().clone() for p in runner.alg.get_policy().parameters()]
    runner.learn(2)
    after = list(runner.alg.get_policy().parameters())
    assert any(not torch.equal(a, b) for a, b in zip(before, after, strict=True))


def test_runner_config_is_fresh_each_time():
    config = tiny()
    first = runner_config(config)
    first["algorithm"]["learning_rate"] = 123.0
    assert runner_config(config)["algorithm"]["learning_rate"] == config.ppo.learning_rate


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = tmp_path_factory.mktemp("train") / "cartpole"
    summary = train(tiny(iterations=3), out, progress=False)
    return out, summary


def test_train_writes_the_policy_folder(trained):
    out, summary = trained
    for name in (
        "policy.pt",
        "policy.onnx",
        "policy.json",
        "checkpoint.pt",
        "train_log.parquet",
        "config.json",
        "manifest.json",
        "summary.json",
    ):
        assert (out / name).is_file(), name
    assert list((out / "tensorboard").iterdir())
    log = pd.read_parquet(out / "train_log.parquet")
    assert list(log["iteration"]) == [0, 1, 2]
    saved = json.loads((out / "summary.json").read_text())
    assert saved == summary and 0.0 <= saved["success_rate"] <= 1.0 and saved["iterations"] == 3
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["seeds"]["experiment"] == 1 and manifest["packages"]["mujoco"] == "4.0.1"
    assert not list(out.parent.glob(".*tmp*"))


def test_the_onnx_export_is_one_self_contained_file(trained, tmp_path):
    """policy.onnx copied alone runs (torch 2.13's exporter had put the weights in policy.onnx.data)."""
    import onnxruntime as ort

    out, _ = trained
    assert [p.name for p in out.glob("policy.onnx*")] == ["policy.onnx"]
    alone = tmp_path / "alone.onnx"
    alone.write_bytes((out / "policy.onnx").read_bytes())
    session = ort.InferenceSession(str(alone))
    contract = PolicyContract.load(out / "policy.json")
    feed = np.zeros((1, contract.input_dim), dtype=np.float32)
    assert session.run(None, {session.get_inputs()[0].name: feed})[0].shape == (1, contract.num_actions)


def test_exported_torchscript_equals_the_eager_policy(trained):
    out, _ = trained
    config = tiny(iterations=3)
    venv, runner = _runner(config)
    runner.load(str(out / "checkpoint.pt"))
    obs = venv.get_observations()
    eager = runner.alg.get_policy()(obs)
    jit = torch.jit.load(str(out / "policy.pt"))
    torch.testing.assert_close(jit(obs["policy"]), eager, rtol=0, atol=1e-6)


def test_policy_json_round_trips(trained):
    out, _ = trained
    contract = PolicyContract.load(out / "policy.json")
    assert PolicyContract.from_json(contract.to_json()) == contract
    assert contract == make_task("cartpole_swingup", robots.load("cartpole")).contract()
    contract.check_robot(robots.load("cartpole"))
    with pytest.raises(ContractError, match="policy joints"):
        contract.check_robot(robots.load("acrobot"))


def test_truncated_contract_is_a_clear_error(tmp_path):
    path = tmp_path / "policy.json"
    path.write_text('{"version": 1, "robot": "cart')
    with pytest.raises(ContractError, match="not valid JSON"):
        PolicyContract.load(path)


def test_same_seed_gives_bit_identical_weights(tmp_path):
    a = train(tiny(iterations=2), tmp_path / "a", progress=False)
    b = train(tiny(iterations=2), tmp_path / "b", progress=False)
    wa = torch.load(tmp_path / "a" / "checkpoint.pt", weights_only=False)["actor_state_dict"]
    wb = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=False)["actor_state_dict"]
    assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)
    assert a["mean_return"] == b["mean_return"]
    other = train(
        dataclasses.replace(tiny(iterations=2), experiment=dataclasses.replace(tiny().experiment, seed=2)),
        tmp_path / "c",
        progress=False,
    )
    wc = torch.load(tmp_path / "c" / "checkpoint.pt", weights_only=False)["actor_state_dict"]
    assert any(not torch.equal(wa[k], wc[k]) for k in wa)
    assert other is not None


def test_resume_continues_the_iteration_count(tmp_path):
    out = tmp_path / "run"
    train(tiny(iterations=2), out, progress=False)
    summary = train(tiny(iterations=2), out, iterations=1, resume=True, progress=False)
    assert summary["iterations"] == 3
    assert list(pd.read_parquet(out / "train_log.parquet")["iteration"]) == [0, 1, 2]


def test_interrupted_training_leaves_nothing(tmp_path, monkeypatch):
    from pipeline.train import rsl_rl_adapter

    calls = {"n": 0}
    original = rsl_rl_adapter.RslRlVecEnv.step

    def interrupt(self, actions):
        calls["n"] += 1
        if calls["n"] > 12:
            raise KeyboardInterrupt
        return original(self, actions)

    monkeypatch.setattr(rsl_rl_adapter.RslRlVecEnv, "step", interrupt)
    with pytest.raises(KeyboardInterrupt):
        train(tiny(iterations=5), tmp_path / "run", progress=False)
    assert list(tmp_path.iterdir()) == []


def test_a_short_cartpole_run_improves_the_return(tmp_path):
    """The same seed trained for 1 and for 20 iterations, each evaluated deterministically on the
    same 32 episodes: the longer run earns a clearly higher return."""
    config = load_config(CONFIGS / "cartpole.toml")
    config = dataclasses.replace(
        config,
        env=dataclasses.replace(config.env, num_envs=256),
        train=dataclasses.replace(config.train, eval_episodes=32, eval_interval=0),
    )
    early = train(config, tmp_path / "early", iterations=1, progress=False)
    late = train(config, tmp_path / "late", iterations=20, progress=False)
    assert late["mean_return"] > 2.0 * early["mean_return"], (early["mean_return"], late["mean_return"])
    assert late["mean_normalised_score"] > early["mean_normalised_score"]


def test_dr_resampling_changes_engine_fields_within_range_and_never_compounds():
    robot = robots.load("panda")
    dr = PRESETS["high"]
    sim = make_simulator("mujoco", robot, 8)
    env = TaskEnv(make_task("panda_reach", robot), sim, dr, seed=3)
    body = sim.model.body("panda_link3").id
    nominal = sim.model.body_mass[body]
    seen = []
    for _ in range(4):
        env.reset(np.arange(8))
        masses = np.array([sim.engine_model(i).body_mass[body] for i in range(8)])
        ratio = masses / nominal
        assert np.all(ratio >= dr.link_mass_scale.low - 1e-12) and np.all(ratio <= dr.link_mass_scale.high + 1e-12)
        assert len(set(np.round(ratio, 12))) == 8  # each environment its own draw
        seen.append(ratio)
    assert not np.allclose(seen[0], seen[1])
    damping = np.array([sim.engine_model(i).dof_damping[1] for i in range(8)])
    assert np.all(damping >= dr.joint_damping_delta.low) and np.all(damping <= dr.joint_damping_delta.high)


def test_latency_delays_the_command_by_exactly_k_steps():
    robot = robots.load("cartpole")
    task = make_task("cartpole_swingup", robot)
    for k in (0, 1, 2):
        dr = dataclasses.replace(PRESETS["none"], action_latency_steps=type(PRESETS["none"].action_latency_steps)(k, k))
        env = TaskEnv(task, make_simulator("mujoco", robot, 1), dr, seed=0)
        start = env.state.joint_vel[0, 0]
        speeds = []
        for step in range(4):
            env.step(np.array([[1.0 if step == 0 else 0.0]]))
            speeds.append(env.state.joint_vel[0, 0] - start)
        first_push = next(i for i, s in enumerate(speeds) if abs(s) > 0.1)
        assert first_push == k


def test_acrobot_tip_height_matches_forward_kinematics():
    robot = robots.load("acrobot")
    task = make_task("acrobot_swingup", robot)
    q = np.random.default_rng(0).uniform(-np.pi, np.pi, (16, 2))
    tip = PointKinematics(robot, "forearm", (0.0, 0.0, 1.0))(q)
    np.testing.assert_allclose(task.tip_height_m(q), tip[:, 2], atol=1e-12)


def test_acrobot_reward_pays_the_goal_height_more_than_holding_the_forearm_folded():
    """Issue 15: with the tip height alone as reward, folding the forearm up (tip level with the
    shoulder) and holding it earned half the maximum at every step and PPO settled there. Now
    hanging earns 0, folded 1/16, any pose at the goal height at least ``goal_weight``, upright 1."""
    task = make_task("acrobot_swingup", robots.load("acrobot"))
    poses = {
        "hanging": (np.pi, 0.0),
        "folded": (np.pi, np.pi),
        "upper arm level, forearm up": (np.pi / 2, -np.pi / 2),  # tip 1 m above the shoulder
        "upright": (0.0, 0.0),
    }
    q = np.array(list(poses.values()))
    ctx = StepContext(JointState(q, np.zeros_like(q)), np.zeros((4, 0)), np.zeros((4, 1)))
    np.testing.assert_allclose(task.tip_height_m(q), [-2.0, 0.0, 1.0, 2.0], atol=1e-12)
    reward = dict(zip(poses, task.reward(ctx, np.zeros((4, 1))), strict=True))
    assert reward["hanging"] == pytest.approx(0.0, abs=1e-12)
    assert reward["folded"] == pytest.approx(1 / 16)
    assert task.in_success(ctx).tolist() == [False, False, True, True]
    assert reward["upper arm level, forearm up"] >= task.goal_weight > 10 * reward["folded"]
    assert reward["upright"] == pytest.approx(1.0)


def test_every_task_has_a_config():
    for name in FIXED_BASE_ROBOTS:
        config = load_config(CONFIGS / f"{name}.toml")
        assert config.experiment.task in TASKS


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (
            "[experiment]\nname='x'\ntask='cartpole_swingup'\nrobot='cartpole'\n[train]\niteratons=3",
            "train.iteratons: unknown key",
        ),
        (
            "[experiment]\nname='x'\ntask='cartpole_swingup'\nrobot='cartpole'\n[env]\nnum_envs='many'",
            "env.num_envs: expected an integer",
        ),
        (
            "[experiment]\nname='x'\ntask='cartpole_swingup'\nrobot='cartpole'\n[env]\nnum_envs=0",
            "env.num_envs: must be positive",
        ),
        (
            "[experiment]\nname='x'\ntask='cartpole_swingup'\nrobot='acrobot'",
            "experiment.robot: task 'cartpole_swingup' is written for robot 'cartpole'",
        ),
        ("[experiment]\nname='x'\ntask='cartpole_swingup'", "experiment.robot: missing"),
        (
            "[experiment]\nname='x'\ntask='cartpole_swingup'\nrobot='cartpole'\n[ppo]\ngamma=1.5",
            "ppo.gamma: must be in",
        ),
    ],
)
def test_bad_config_values_are_refused_naming_the_key(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message):
        load_config(path)


@pytest.mark.parametrize(
    ("ranges", "message"),
    [
        ("link_mass_scale = [1.2, 0.8]", "link_mass_scale: low 1.2 is above high 0.8"),
        ("joint_friction_delta = [-1.0, 0.1]", "joint_friction_delta"),
        ("mass_scale = [1, 2]", "mass_scale: unknown key"),
    ],
)
def test_bad_randomization_ranges_are_refused(tmp_path, ranges, message):
    path = tmp_path / "bad.toml"
    path.write_text(
        f"[experiment]\nname='x'\ntask='cartpole_swingup'\nrobot='cartpole'\n[randomization]\npreset='low'\n[randomization.ranges]\n{ranges}\n"
    )
    with pytest.raises(ParamError, match=message):
        load_config(path)


def test_bad_config_on_the_command_line_exits_2_without_output(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("[experiment]\nname='x'\ntask='nope'\nrobot='cartpole'\n")
    result = subprocess.run(
        [sys.executable, "-m", "pipeline", "train", "--config", str(path), "--out", str(tmp_path / "out")],
        capture_output=True,
        text=True,
    )
    assert result.returncode == 2 and "experiment.task: unknown task 'nope'" in result.stderr
    assert "Traceback" not in result.stderr and not (tmp_path / "out").exists()


def test_config_json_holds_the_resolved_randomization(policy_dir):
    saved = json.loads((policy_dir / "config.json").read_text())
    assert DomainRandomization.from_dict(saved["randomization"]) == tiny(iterations=2).randomization


@pytest.mark.parametrize("threads", [1, 2])
def test_env_threads_reach_the_mujoco_batch(threads, tmp_path):
    from pipeline.stages.train import _set_up

    config = tiny()
    config = dataclasses.replace(config, env=dataclasses.replace(config.env, threads=threads))
    session = _set_up(config, tmp_path / "out", iterations=1, device="cpu", resume=False)
    assert session.venv.env.sim.batch.nthread == threads


def test_pd_targets_are_clipped_to_the_joint_limits_by_the_contract():
    """The contract clips PD targets to the actuated joints' position limits, the one place that
    every engine's evaluator (and training) shares, and records them in policy.json; a torque
    robot's commands are untouched. Catches targets past the limits (HEAD: the Panda's joint 4 at
    default - 1 rad = -3.356 rad against its -3.0718 limit, which only MuJoCo's soft limit absorbed)."""
    panda = robots.load("panda")
    contract = make_task("panda_reach", panda).contract()
    lower, upper = panda.position_limits()
    q0 = np.array(panda.default_pose)
    low, high = contract.command(-np.ones((1, 7)))[0], contract.command(np.ones((1, 7)))[0]
    np.testing.assert_array_equal(low, np.maximum(q0 - 1.0, lower))
    np.testing.assert_array_equal(high, np.minimum(q0 + 1.0, upper))
    assert low[3] == lower[3] == -3.0718  # joint 4, where reach episodes went to -3.36
    assert contract.target_limits == tuple(zip(lower, upper, strict=True))
    assert PolicyContract.from_json(contract.to_json()) == contract
    cartpole = make_task("cartpole_swingup", robots.load("cartpole")).contract()
    assert cartpole.target_limits == ()
    np.testing.assert_array_equal(cartpole.command(np.array([[1.0], [-0.5]])), [[30.0], [-15.0]])


def test_unlimited_target_sides_are_null_in_policy_json():
    """An unlimited side (a continuous joint of a user's PD robot) is null in policy.json, which
    stays strict JSON (no Infinity), and reads back as infinite. Catches a contract without
    target_limits (HEAD) and one that writes Infinity, which other JSON readers refuse."""
    contract = make_task("panda_reach", robots.load("panda")).contract()
    limits = ((-np.inf, 1.0), (0.5, np.inf), *contract.target_limits[2:])
    contract = dataclasses.replace(contract, target_limits=limits)
    text = contract.to_json()

    def refuse(name):
        raise AssertionError(f"policy.json holds {name}")

    data = json.loads(text, parse_constant=refuse)
    assert data["target_limits"][:2] == [[None, 1.0], [0.5, None]]
    assert PolicyContract.from_json(text) == contract


def test_an_older_contract_version_is_one_line_and_exit_2(trained, tmp_path):
    """A policy.json of contract version 1 (before target_limits) is refused as one line naming its
    version, exit code 2, nothing written. Catches a reader that takes it (HEAD: version 1 was
    current) or one that fails on the missing field with a traceback."""
    out, _ = trained
    old = tmp_path / "old"
    old.mkdir()
    for name in ("policy.pt", "policy.json"):
        (old / name).write_bytes((out / name).read_bytes())
    data = json.loads((old / "policy.json").read_text())
    data["version"] = 1
    data.pop("target_limits", None)
    (old / "policy.json").write_text(json.dumps(data))
    with pytest.raises(ContractError, match="version 1"):
        PolicyContract.load(old / "policy.json")
    result = subprocess.run(
        [sys.executable, "-m", "pipeline", "evaluate", "--policy", str(old), "--out", str(tmp_path / "eval")],
        capture_output=True,
        text=True,
    )
    assert result.returncode == 2 and "version 1" in result.stderr and "retrain" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and "Traceback" not in result.stderr
    assert not (tmp_path / "eval").exists()
