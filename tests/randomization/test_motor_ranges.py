"""The DR ranges of the actuator dynamics (motor_time_constant_s, torque_speed_limit) and the
``matched-<profile>`` level: draws, their stream, validation, scaling, recorded configs."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import robots
from pipeline.config import load_config
from randomization import PARAM_FIELDS, PRESETS, DomainRandomization, ParamBatch, ParamError, Range, resolve
from randomization.distributions import MATCHED_MOTOR_HALF_WIDTH, MATCHED_WIDTH
from randomization.nominal import OnNominal
from randomization.params import MOTOR_FIELDS, PhysicsParams
from randomization.profiles import PROFILES
from tests.support import CONFIGS

PANDA = robots.load("panda")
GO1 = robots.load("go1")
MOTOR = DomainRandomization(motor_time_constant_s=Range(0.01, 0.03), torque_speed_limit=Range(1.0, 2.0))


def with_motor(dr: DomainRandomization) -> DomainRandomization:
    return dataclasses.replace(
        dr, motor_time_constant_s=MOTOR.motor_time_constant_s, torque_speed_limit=MOTOR.torque_speed_limit
    )


def test_motor_draws_are_per_environment_within_range_shared_by_its_actuators():
    batch = MOTOR.sample_params(PANDA, 16, np.random.default_rng(2))
    for name, (low, high) in (("motor_time_constant_s", (0.01, 0.03)), ("torque_speed_limit", (1.0, 2.0))):
        values = getattr(batch, name)
        assert values.shape == (16, len(PANDA.actuated))
        assert np.all((values >= low) & (values <= high))
        assert np.all(values == values[:, :1])  # one motor type per environment
        assert len(np.unique(values[:, 0])) == 16


@pytest.mark.parametrize("robot", [PANDA, GO1], ids=["panda", "go1"])
@pytest.mark.parametrize("preset", ["low", "high"])
def test_actuator_ranges_shift_no_other_draw(robot, preset):
    """Every other sample -- physical, then what the environment draws from the same generator next
    -- is the same with or without actuator ranges: configs without them sample as before."""
    plain = PRESETS[preset]
    lagged = with_motor(plain)
    rngs = [np.random.default_rng([7, 1, 3, 2]) for _ in range(2)]
    a, b = (dr.sample_params(robot, 3, rng) for dr, rng in zip((plain, lagged), rngs, strict=True))
    for name in PARAM_FIELDS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    np.testing.assert_array_equal(plain.sample_latency(3, rngs[0]), lagged.sample_latency(3, rngs[1]))
    np.testing.assert_array_equal(rngs[0].uniform(size=5), rngs[1].uniform(size=5))
    assert np.all(a.motor_time_constant_s == 0) and np.all(b.motor_time_constant_s >= 0.01)


@pytest.mark.parametrize("robot", [PANDA, GO1], ids=["panda", "go1"])
def test_sample_params_leaves_the_generator_where_the_documented_draws_do(robot):
    """After ``sample_params`` with actuator ranges, the generator is exactly where the draws the
    module docstring lists before them leave it (what the code drew before they existed): the
    environment's later draws from it (latency, noise, bias) are unchanged."""
    dr = with_motor(PRESETS["high"])
    used, documented = np.random.default_rng([5, 1, 0, 0]), np.random.default_rng([5, 1, 0, 0])
    dr.sample_params(robot, 2, used)
    nominal = ParamBatch.nominal(robot, 2)
    for name in PARAM_FIELDS:
        shape = getattr(nominal, name).shape
        getattr(dr, name).sample(documented, (2, min(shape[1], 1)) if name == "foot_friction_scale" else shape)
    if robot.floating_base:
        dr.base_payload_kg.sample(documented, 2)
    assert used.bit_generator.state == documented.bit_generator.state


def test_neutral_actuator_ranges_stay_out_of_the_recorded_config():
    assert not set(MOTOR_FIELDS) & set(PRESETS["low"].to_dict())
    assert DomainRandomization.from_dict(PRESETS["low"].to_dict()) == PRESETS["low"]
    data = MOTOR.to_dict()
    assert data["motor_time_constant_s"] == [0.01, 0.03] and data["torque_speed_limit"] == [1.0, 2.0]
    assert DomainRandomization.from_dict(data) == MOTOR


@pytest.mark.parametrize(
    ("ranges", "message"),
    [
        ({"motor_time_constant_s": [-0.01, 0.02]}, "randomization.motor_time_constant_s: low -0.01 must be >= 0"),
        ({"torque_speed_limit": [-1, 2]}, "randomization.torque_speed_limit: low -1 must be >= 0"),
        (
            {"torque_speed_limit": [0, 2]},
            "randomization.torque_speed_limit: 0 means no limit and values near 0 the strongest ones: "
            "low must be > 0 unless the range is [0, 0], got [0, 2]",
        ),
        ({"motor_time_constant_s": [0.03, 0.01]}, "randomization.motor_time_constant_s: low 0.03 is above high 0.01"),
    ],
)
def test_bad_actuator_ranges_are_one_line_errors(ranges, message):
    with pytest.raises(ParamError) as info:
        resolve("low", ranges)
    assert str(info.value) == message


def test_bad_batch_values_are_refused():
    batch = ParamBatch.nominal(PANDA, 2)
    batch.motor_time_constant_s[0, 0] = -1e-3
    with pytest.raises(ParamError, match="motor_time_constant_s: values must be >= 0"):
        batch.validate(PANDA)


def test_scaling_the_actuator_ranges():
    doubled = MOTOR.scaled(2.0)
    assert doubled.motor_time_constant_s == Range(0.02, 0.06)
    # A torque-speed limit scales as a severity (1 / limit): twice as wide is twice as strong.
    assert doubled.torque_speed_limit == Range(0.5, 1.0)
    assert MOTOR.scaled(0.0).torque_speed_limit == Range(0.0, 0.0)
    assert PRESETS["medium"].scaled(3.0).torque_speed_limit == Range(0.0, 0.0)


def test_a_calibrated_nominal_keeps_the_motor_draws():
    nominal = PhysicsParams(link_mass_scale={PANDA.link_names[-1]: 1.2})
    batch = OnNominal(MOTOR, nominal).sample_params(PANDA, 4, np.random.default_rng(0))
    direct = MOTOR.sample_params(PANDA, 4, np.random.default_rng(0))
    np.testing.assert_array_equal(batch.motor_time_constant_s, direct.motor_time_constant_s)
    np.testing.assert_array_equal(batch.torque_speed_limit, direct.torque_speed_limit)
    assert batch.link_mass_scale[0, -1] == pytest.approx(1.2)


def _profile_values(profile) -> dict[str, float]:
    """The profile's terms as the DR ranges express them."""
    phys, loop = profile.physics, profile.loop
    return {
        "link_mass_scale": 1 + phys.mass_error,
        "link_com_offset_m": phys.com_offset_m,
        "link_inertia_scale": 1 + phys.inertia_error,
        "joint_damping_delta": phys.viscous_damping,
        "joint_friction_delta": phys.coulomb_friction,
        "joint_armature_delta": phys.armature_error,
        "pd_gain_scale": 1 + phys.pd_gain_error,
        "torque_limit_scale": phys.torque_limit_scale,
        "foot_friction_scale": 1 + phys.ground_friction_error,
        "motor_time_constant_s": profile.proxy.motor_time_constant_s,
        "torque_speed_limit": profile.proxy.torque_speed_limit,
        "action_latency_steps": loop.latency_steps,
        "obs_noise_scale": loop.noise_scale,
        "obs_bias_scale": loop.bias_scale,
    }


@pytest.mark.parametrize("name", list(PROFILES))
def test_matched_level_is_centred_on_its_profile(name):
    profile, dr = PROFILES[name], resolve(f"matched-{name}")
    for field, value in _profile_values(profile).items():
        r = getattr(dr, field)
        assert r.low - 1e-12 <= value <= r.high + 1e-12, (field, value, r)
        if field == "action_latency_steps":
            assert (r.low, r.high) == (max(value - 1, 0), value + 1)
        elif field in MOTOR_FIELDS:
            assert r.high - r.low == pytest.approx(2 * MATCHED_MOTOR_HALF_WIDTH * value)
        elif r.low > 0 or field == "link_com_offset_m":  # not clipped at 0: centred, with "low"'s width
            width = getattr(PRESETS[MATCHED_WIDTH], field)
            assert (r.low + r.high) / 2 == pytest.approx(value)
            assert r.high - r.low == pytest.approx(width.high - width.low)
    assert dr.push_force_n == Range(0.0, 0.0) and dr.base_payload_kg == Range(0.0, 0.0)


def test_matched_severe_randomises_what_the_profile_perturbs():
    dr = resolve("matched-severe")
    assert dr.motor_time_constant_s == Range(0.015, 0.025)
    assert dr.torque_speed_limit == Range(0.75, 1.25)
    batch = dr.sample_params(PANDA, 64, np.random.default_rng(1))
    assert batch.motor_time_constant_s.min() >= 0.015 and batch.torque_speed_limit.max() <= 1.25
    # An override still replaces a matched range.
    assert resolve("matched-severe", {"motor_time_constant_s": 0.0}).motor_time_constant_s == Range(0.0, 0.0)


@pytest.mark.parametrize(
    ("level", "message"),
    [
        (
            "matched-bogus",
            "randomization.preset: unknown profile 'bogus' in 'matched-bogus' (profiles: nominal, mild, moderate, severe)",
        ),
        (
            "matched",
            "randomization.preset: 'matched' names no profile (matched-<profile>, profiles: nominal, mild, moderate, severe)",
        ),
    ],
)
def test_unknown_matched_profile_is_a_one_line_error(level, message):
    with pytest.raises(ParamError) as info:
        resolve(level)
    assert str(info.value) == message


def test_matched_level_in_a_config_file(tmp_path):
    text = (CONFIGS / "regress" / "cartpole.toml").read_text()
    good = tmp_path / "good.toml"
    good.write_text(text.replace('preset = "low"', 'preset = "matched-moderate"'))
    assert load_config(good).randomization == resolve("matched-moderate")
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace('preset = "low"', 'preset = "matched-nope"'))
    # A user error like every bad level (the CLI's USER_ERRORS: one line, exit 2).
    with pytest.raises(ParamError) as info:
        load_config(bad)
    assert "unknown profile 'nope'" in str(info.value) and "\n" not in str(info.value)
