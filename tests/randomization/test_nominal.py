"""A calibrated training nominal: DR draws compose onto it; the config key is strict; no key, no change."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import robots
from pipeline.config import ConfigError, load_config
from pipeline.env import TaskEnv
from pipeline.sim import make_simulator
from pipeline.stages import evaluate as evaluate_stage
from pipeline.stages.train import training_distribution
from pipeline.tasks import make_task
from randomization import PARAM_FIELDS, ParamBatch, PhysicsParams, resolve
from randomization.nominal import OnNominal, compose
from randomization.streams import episode_rng
from tests.support import CONFIGS, tiny

REPO = Path(__file__).resolve().parents[2]
CALIBRATED = PhysicsParams(
    link_mass_scale={"cart": 1.1, "pole": 1.2},
    link_com_offset_m={"pole": (0.0, 0.0, 0.01)},
    link_inertia_scale={"pole": 1.3},
    joint_damping_delta={"slider": -0.05, "hinge": 0.02},
    joint_friction_delta={"hinge": 0.03},
    joint_armature_delta={"slider": 0.2},
)
"""What calibrate might write for the cart-pole (a negative damping delta: below the URDF's 0.1)."""


@pytest.fixture(scope="module")
def cartpole():
    return robots.load("cartpole")


def _config_with(tmp_path: Path, nominal_line: str, params: dict | None = None) -> Path:
    """The shipped cart-pole config plus ``nominal_line`` under [randomization], with ``params``
    written to tmp_path/cal/params.json."""
    if params is not None:
        (tmp_path / "cal").mkdir(exist_ok=True)
        (tmp_path / "cal" / "params.json").write_text(json.dumps(params))
    text = (CONFIGS / "cartpole.toml").read_text().replace("[randomization]\n", f"[randomization]\n{nominal_line}\n")
    path = tmp_path / "cfg" / "calibrated.toml"
    path.parent.mkdir(exist_ok=True)
    path.write_text(text)
    return path


def test_compose_multiplies_scales_and_adds_deltas(cartpole):
    nominal = ParamBatch.from_params(cartpole, CALIBRATED, 1)
    draw = resolve("medium").sample_params(cartpole, 4, np.random.default_rng(0))
    out = compose(nominal, draw)
    assert np.array_equal(out.link_mass_scale, nominal.link_mass_scale * draw.link_mass_scale)
    assert np.array_equal(out.link_inertia_scale, nominal.link_inertia_scale * draw.link_inertia_scale)
    assert np.array_equal(out.link_com_offset_m, nominal.link_com_offset_m + draw.link_com_offset_m)
    assert np.array_equal(out.joint_damping_delta, nominal.joint_damping_delta + draw.joint_damping_delta)
    assert np.array_equal(out.torque_limit_scale, draw.torque_limit_scale)  # nominal 1: the draw's own
    # A neutral draw gives exactly the nominal, and the result stays relative to the URDF nominal.
    neutral = compose(nominal, ParamBatch.nominal(cartpole, 1))
    assert all(np.array_equal(getattr(neutral, f), getattr(nominal, f)) for f in PARAM_FIELDS)


def test_a_dr_draw_on_a_calibrated_nominal_is_the_same_draw_composed(cartpole):
    """Environment i's episode-0 parameters on the nominal = compose(nominal, the draw of an
    uncalibrated environment with the same seed); latency and noise draws are unchanged (paired)."""
    task, dr, n, seed = make_task("cartpole_swingup", cartpole), resolve("medium"), 5, 7
    plain = TaskEnv(task, make_simulator("mujoco", cartpole, n), dr, seed)
    on = TaskEnv(task, make_simulator("mujoco", cartpole, n), OnNominal(dr, CALIBRATED), seed)
    nominal = ParamBatch.from_params(cartpole, CALIBRATED, 1)
    expected = compose(nominal, plain.sim.params)
    for f in PARAM_FIELDS:
        assert np.array_equal(getattr(on.sim.params, f), getattr(expected, f)), f
    first = dr.sample_params(cartpole, 1, episode_rng(seed, "world", 0, 0))
    assert np.array_equal(on.sim.params.link_mass_scale[0], (nominal.link_mass_scale * first.link_mass_scale)[0])
    assert np.array_equal(on.latency, plain.latency) and np.array_equal(on.noise_scale, plain.noise_scale)
    assert not np.array_equal(on.sim.params.link_mass_scale, plain.sim.params.link_mass_scale)


def test_the_config_key_makes_the_calibrated_parameters_the_training_nominal(tmp_path, cartpole):
    path = _config_with(tmp_path, 'nominal = "../cal/params.json"', CALIBRATED.to_dict())
    config = load_config(path)
    assert config.nominal.params == CALIBRATED
    assert config.nominal.path == str((tmp_path / "cal" / "params.json").resolve())
    stored = config.to_dict()["nominal"]
    assert stored["path"] == config.nominal.path and PhysicsParams.from_dict(stored["params"]) == CALIBRATED
    dist = training_distribution(config)
    draw = dist.sample_params(cartpole, 3, np.random.default_rng(1))
    plain = config.randomization.sample_params(cartpole, 3, np.random.default_rng(1))
    assert np.allclose(draw.link_mass_scale, plain.link_mass_scale * [1.1, 1.2])
    assert dist.action_latency_steps == config.randomization.action_latency_steps


def test_no_key_is_todays_config():
    config = load_config(CONFIGS / "cartpole.toml")
    assert config.nominal is None and "nominal" not in config.to_dict()
    assert training_distribution(config) is config.randomization


@pytest.mark.parametrize(
    ("line", "params", "message"),
    [
        ('nominal = "../cal/params.json"', {"link_mass_scale": {"wheel": 1.1}}, "robot 'cartpole' has no such link"),
        ('nominal = "../cal/params.json"', {"joint_damping_delta": {"knee": 0.1}}, "has no such joint"),
        ('nominal = "../cal/params.json"', {"mass": {"cart": 1.1}}, "unknown physics parameter(s): mass"),
        ('nominal = "../cal/params.json"', {"link_mass_scale": {"cart": -1.0}}, "scales must be positive"),
        ('nominal = "../cal/params.json"', ["not", "a", "table"], "expected the PhysicsParams JSON object"),
        ('nominal = "../cal/missing.json"', None, "no such file"),
        ("nominal = 3", None, "randomization.nominal: expected the path of a params.json"),
    ],
)
def test_a_bad_nominal_is_one_config_error_line(tmp_path, line, params, message):
    path = _config_with(tmp_path, line, params)
    with pytest.raises(ConfigError) as err:
        load_config(path)
    assert message in str(err.value) and "\n" not in str(err.value) and str(path) in str(err.value)


def test_a_nominal_calibrated_for_another_robot_is_refused(tmp_path):
    path = _config_with(tmp_path, 'nominal = "../cal/params.json"', {})
    (tmp_path / "cal" / "summary.json").write_text(json.dumps({"robot": "panda"}))
    with pytest.raises(ConfigError, match="calibrated for robot 'panda', not 'cartpole'"):
        load_config(path)


def test_a_top_level_nominal_is_refused(tmp_path):
    path = tmp_path / "x.toml"
    path.write_text('nominal = "p.json"\n' + (CONFIGS / "cartpole.toml").read_text())  # a top-level key
    with pytest.raises(ConfigError, match=r"nominal: unknown key \(a calibrated nominal is \[randomization\]"):
        load_config(path)


def test_a_bad_nominal_on_the_command_line_exits_2_in_one_line(tmp_path):
    path = _config_with(tmp_path, 'nominal = "../cal/params.json"', {"link_mass_scale": {"wheel": 1.1}})
    cmd = [sys.executable, "-m", "pipeline", "train", "--config", str(path), "--out", str(tmp_path / "p")]
    result = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
    assert result.returncode == 2 and result.stdout == ""
    assert result.stderr.count("\n") == 1 and "link_mass_scale.wheel" in result.stderr


def test_evaluate_puts_the_source_and_mujoco_dr_on_the_training_nominal(tmp_path, cartpole):
    config = dataclasses.replace(
        tiny(), nominal=load_config(_config_with(tmp_path, 'nominal = "../cal/params.json"', {})).nominal
    )
    config = dataclasses.replace(config, nominal=dataclasses.replace(config.nominal, params=CALIBRATED))
    policy = tmp_path / "policy"
    policy.mkdir()
    (policy / "config.json").write_text(json.dumps(config.to_dict()))
    domains = {
        d.name: d
        for d in evaluate_stage.make_domains(evaluate_stage.DEFAULT_TARGETS, policy, evaluate_stage.load_profiles(None))
    }
    for name in ("mujoco", "mujoco-dr"):
        assert isinstance(domains[name].randomization, OnNominal) and domains[name].randomization.nominal == CALIBRATED
    assert domains["mujoco-dr"].randomization.randomization == config.randomization
    # PyBullet cannot express a fitted armature: it stays at the URDF nominal, as the proxy profiles do.
    assert domains["proxy-moderate"].randomization == evaluate_stage.NO_RANDOMIZATION
    assert domains["pybullet"].randomization == evaluate_stage.NO_RANDOMIZATION
    source = domains["mujoco"].randomization.sample_params(cartpole, 2, np.random.default_rng(0))
    assert np.array_equal(source.link_mass_scale, [[1.1, 1.2], [1.1, 1.2]])
    # Without the section (every policy trained before): the plain distributions.
    (policy / "config.json").write_text(json.dumps(tiny().to_dict()))
    plain = evaluate_stage.make_domains(evaluate_stage.DEFAULT_TARGETS, policy, evaluate_stage.load_profiles(None))
    assert all(not isinstance(d.randomization, OnNominal) for d in plain)
