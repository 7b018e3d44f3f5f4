"""Domain-randomisation distributions: determinism, bounds, validation messages, scaling, presets."""

from __future__ import annotations

import math

import numpy as np
import pytest

import robots
from randomization import PARAM_FIELDS, PRESETS, DomainRandomization, ParamBatch, ParamError, Range, resolve

ROBOTS = {name: robots.load(name) for name in ("panda", "cartpole", "go1")}
HIGH = PRESETS["high"]


def arrays(batch: ParamBatch) -> dict[str, np.ndarray]:
    return {name: getattr(batch, name) for name in PARAM_FIELDS}


def assert_batches_equal(a: ParamBatch, b: ParamBatch) -> None:
    for name in PARAM_FIELDS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


@pytest.mark.parametrize("robot_name", ROBOTS)
def test_same_seed_same_samples_different_seed_differs(robot_name):
    robot = ROBOTS[robot_name]
    a = HIGH.sample_params(robot, 8, np.random.default_rng(3))
    b = HIGH.sample_params(robot, 8, np.random.default_rng(3))
    c = HIGH.sample_params(robot, 8, np.random.default_rng(4))
    assert_batches_equal(a, b)
    for name in PARAM_FIELDS:
        if getattr(a, name).size:  # a robot without feet has no foot columns
            assert not np.array_equal(getattr(a, name), getattr(c, name)), name


@pytest.mark.parametrize("robot_name", ROBOTS)
def test_every_sample_within_its_range_with_documented_shapes(robot_name):
    robot = ROBOTS[robot_name]
    n, nl, nj, na = 256, len(robot.link_names), robot.n_joints, len(robot.actuated)
    batch = HIGH.sample_params(robot, n, np.random.default_rng(0))
    shapes = {
        "link_mass_scale": (n, nl),
        "link_com_offset_m": (n, nl, 3),
        "link_inertia_scale": (n, nl),
        "joint_damping_delta": (n, nj),
        "joint_friction_delta": (n, nj),
        "joint_armature_delta": (n, nj),
        "pd_gain_scale": (n, na),
        "torque_limit_scale": (n, na),
        "foot_friction_scale": (n, len(robot.feet)),
    }
    for name, values in arrays(batch).items():
        r = getattr(HIGH, name)
        assert values.shape == shapes[name], name
        if name == "link_mass_scale" and robot.floating_base:
            continue  # the base payload scales the base link's mass beyond the range (its own test)
        assert np.all((values >= r.low) & (values <= r.high)), name
        if name == "foot_friction_scale":
            # One ground per environment: one draw shared by its feet, independent across environments.
            assert np.all(values == values[:, :1]) and np.unique(values).size == (n if values.size else 0)
            continue
        # Independent per env / link / joint / axis: not one value broadcast.
        assert np.unique(values).size == values.size, name
    batch.validate(robot)


def test_none_samples_equal_nominal():
    for robot in ROBOTS.values():
        assert_batches_equal(
            PRESETS["none"].sample_params(robot, 5, np.random.default_rng(0)), ParamBatch.nominal(robot, 5)
        )
        assert PRESETS["none"].sample_params(robot, 5, np.random.default_rng(0)).non_nominal() == ()
    assert PRESETS["none"] == DomainRandomization()


def test_sampling_never_compounds_and_arrays_are_fresh():
    robot = ROBOTS["panda"]
    first = HIGH.sample_params(robot, 4, np.random.default_rng(7))
    reference = {k: v.copy() for k, v in arrays(first).items()}
    for values in arrays(first).values():
        values *= 10.0  # a caller mutating its batch must not leak into later samples
    second = HIGH.sample_params(robot, 4, np.random.default_rng(7))
    for name in PARAM_FIELDS:
        np.testing.assert_array_equal(getattr(second, name), reference[name], err_msg=name)
        assert not np.shares_memory(getattr(first, name), getattr(second, name)), name
    assert_batches_equal(
        ParamBatch.nominal(robot, 4), PRESETS["none"].sample_params(robot, 4, np.random.default_rng(7))
    )


def test_draw_order_is_fixed_one_range_does_not_shift_others():
    robot = ROBOTS["panda"]
    narrow = resolve("high", {"link_mass_scale": 1.0})
    a = HIGH.sample_params(robot, 6, np.random.default_rng(11))
    b = narrow.sample_params(robot, 6, np.random.default_rng(11))
    assert np.all(b.link_mass_scale == 1.0)
    for name in PARAM_FIELDS[1:]:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


@pytest.mark.parametrize(
    ("overrides", "key", "fragment"),
    [
        ({"link_mass_scale": [1.2, 0.8]}, "randomization.link_mass_scale", "low 1.2 is above high 0.8"),
        ({"link_com_offset_m": [0.0, math.inf]}, "randomization.link_com_offset_m", "must be finite"),
        ({"pd_gain_scale": [math.nan, 1.0]}, "randomization.pd_gain_scale", "must be finite"),
        ({"torque_limit_scale": [0.0, 1.0]}, "randomization.torque_limit_scale", "must be > 0"),
        ({"link_inertia_scale": -0.5}, "randomization.link_inertia_scale", "must be > 0"),
        ({"joint_damping_delta": [-0.1, 0.1]}, "randomization.joint_damping_delta", "must be >= 0"),
        ({"joint_friction_delta": [-0.1, 0.0]}, "randomization.joint_friction_delta", "must be >= 0"),
        ({"joint_armature_delta": [-1e-3, 0.0]}, "randomization.joint_armature_delta", "must be >= 0"),
        ({"obs_noise_scale": [-1.0, 1.0]}, "randomization.obs_noise_scale", "must be >= 0"),
        ({"obs_bias_scale": [-1.0, 1.0]}, "randomization.obs_bias_scale", "must be >= 0"),
        ({"push_force_n": [-5.0, 5.0]}, "randomization.push_force_n", "must be >= 0"),
        ({"push_probability": [0.0, 1.5]}, "randomization.push_probability", "must be <= 1"),
        ({"action_latency_steps": [0, 1.5]}, "randomization.action_latency_steps", "must be integers"),
        ({"action_latency_steps": [-1, 1]}, "randomization.action_latency_steps", "must be >= 0"),
        ({"mass_scale": [0.9, 1.1]}, "randomization.mass_scale", "unknown key"),
        ({"link_mass_scale": [0.9, 1.0, 1.1]}, "randomization.link_mass_scale", "expected [low, high]"),
        ({"link_mass_scale": ["0.9", 1.1]}, "randomization.link_mass_scale", "expected [low, high]"),
        ({"link_mass_scale": True}, "randomization.link_mass_scale", "expected [low, high]"),
    ],
)
def test_invalid_ranges_raise_param_error_naming_the_key(overrides, key, fragment):
    for build in (lambda: DomainRandomization.from_dict(overrides), lambda: resolve("low", overrides)):
        with pytest.raises(ParamError) as info:
            build()
        assert f"{key}: " in str(info.value)
        assert fragment in str(info.value)


def test_direct_construction_is_validated_before_sampling():
    dr = DomainRandomization(link_mass_scale=Range(1.2, 0.8))
    with pytest.raises(ParamError, match=r"randomization\.link_mass_scale: low 1\.2 is above high 0\.8"):
        dr.sample_params(ROBOTS["cartpole"], 2, np.random.default_rng(0))
    with pytest.raises(ParamError, match=r"sweep\.dr\.link_mass_scale"):
        dr.validate("sweep.dr")
    with pytest.raises(ParamError, match=r"randomization\.action_latency_steps: .*integers"):
        DomainRandomization(action_latency_steps=Range(0.0, 0.5)).sample_latency(3, np.random.default_rng(0))


def test_from_dict_forms_and_round_trip():
    dr = DomainRandomization.from_dict({"link_mass_scale": [0.9, 1.1], "action_latency_steps": 2})
    assert dr.link_mass_scale == Range(0.9, 1.1)
    assert dr.action_latency_steps == Range(2.0, 2.0)
    assert dr.pd_gain_scale == Range(1.0, 1.0)
    for preset in PRESETS.values():
        assert DomainRandomization.from_dict(preset.to_dict()) == preset
    with pytest.raises(ParamError, match=r"^sweep\.levels\.mass_scale: unknown key"):
        DomainRandomization.from_dict({"mass_scale": 1.0}, where="sweep.levels")


def test_resolve_presets_and_overrides():
    dr = resolve("medium", {"push_force_n": [0, 20], "pd_gain_scale": 1.0})
    assert dr.push_force_n == Range(0.0, 20.0)
    assert dr.pd_gain_scale == Range(1.0, 1.0)
    assert dr.link_mass_scale == PRESETS["medium"].link_mass_scale
    assert resolve("low", None) == PRESETS["low"]
    with pytest.raises(ParamError) as info:
        resolve("extreme", None)
    assert str(info.value) == "randomization.preset: unknown preset 'extreme' (choose from none, low, medium, high)"


def test_base_payload_scales_the_base_mass_of_legged_robots_only():
    go1, panda = robots.load("go1"), robots.load("panda")
    dr = DomainRandomization(base_payload_kg=Range(2.0, 2.0))
    base = go1.link_names.index(go1.base_link)
    trunk_kg = next(li.mass_kg for li in go1.urdf.inertials if li.name == "trunk")
    batch = dr.sample_params(go1, 4, np.random.default_rng(0))
    np.testing.assert_allclose(batch.link_mass_kg(go1)[:, base], trunk_kg + 2.0)
    others = np.delete(batch.link_mass_scale, base, axis=1)
    assert np.all(others == 1.0)
    fixed = dr.sample_params(panda, 4, np.random.default_rng(0))
    assert np.all(fixed.link_mass_scale == 1.0)


def test_presets_grow_with_level():
    def width(dr, name):
        r = getattr(dr, name)
        return r.high - r.low

    for name in PRESETS["none"].to_dict():
        widths = [width(PRESETS[level], name) for level in ("none", "low", "medium", "high")]
        assert widths[0] == 0.0, name
        assert 0.0 < widths[1] < widths[2] < widths[3], name


def test_scaled_zero_is_none_and_two_doubles_half_widths():
    for preset in PRESETS.values():
        assert preset.scaled(0) == PRESETS["none"]
        assert preset.scaled(1) == preset
    low, doubled = PRESETS["low"], PRESETS["low"].scaled(2)
    for name, (lo, hi) in low.to_dict().items():
        new = getattr(doubled, name)
        assert (new.high - new.low) / 2 == pytest.approx(hi - lo), name
        neutral = 1.0 if name.endswith("_scale") and not name.startswith("obs_") else 0.0
        assert new.low - neutral == pytest.approx(2 * (lo - neutral)), name
    assert doubled.link_mass_scale == Range(pytest.approx(0.8), pytest.approx(1.2))
    assert doubled.action_latency_steps == Range(0.0, 2.0)
    # Latency rounds to whole steps; the probability is clipped to [0, 1]; scales stay positive or raise.
    assert PRESETS["high"].scaled(1.5).action_latency_steps == Range(0.0, 5.0)
    assert resolve("none", {"push_probability": [0.5, 0.6]}).scaled(3).push_probability == Range(1.0, 1.0)
    with pytest.raises(ParamError, match=r"randomization\.link_mass_scale: .*> 0"):
        PRESETS["high"].scaled(4)
    with pytest.raises(ParamError, match="factor"):
        PRESETS["low"].scaled(-1)


def test_latency_samples_are_integers_within_bounds_and_hit_both_ends():
    dr = resolve("none", {"action_latency_steps": [1, 3]})
    latency = dr.sample_latency(2000, np.random.default_rng(0))
    assert latency.dtype == np.int64 and latency.shape == (2000,)
    assert set(np.unique(latency).tolist()) == {1, 2, 3}
    np.testing.assert_array_equal(latency, dr.sample_latency(2000, np.random.default_rng(0)))
    assert set(np.unique(HIGH.sample_latency(2000, np.random.default_rng(1))).tolist()) == {0, 1, 2, 3}
    assert np.all(PRESETS["none"].sample_latency(10, np.random.default_rng(0)) == 0)


def test_range_sample_exact_when_degenerate():
    r = Range(0.3, 0.3)
    assert np.all(r.sample(np.random.default_rng(0), (4, 2)) == 0.3)
    u = Range(-1.0, 2.0).sample(np.random.default_rng(0), 10_000)
    assert u.min() >= -1.0 and u.max() <= 2.0 and abs(u.mean() - 0.5) < 0.05
