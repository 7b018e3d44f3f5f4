"""Reality profiles split by where they act: physics terms compose onto any parameters, proxy terms
reach only the proxy, loop terms only the environment; the flat table form round-trips."""

from __future__ import annotations

import numpy as np
import pytest

import robots
from randomization import ParamBatch, ParamError
from randomization.profiles import PROFILES, ROBUSTNESS_GRID, LoopTerms, PhysicsTerms, ProxyTerms, make_profile
from tests.support import ROBOT_NAMES


def test_every_flat_key_belongs_to_exactly_one_group():
    groups = [PhysicsTerms, ProxyTerms, LoopTerms]
    names = [f for g in groups for f in g.__dataclass_fields__]
    assert len(names) == len(set(names))
    flat = PROFILES["severe"].to_dict()
    assert set(flat) == {"name", *names}


@pytest.mark.parametrize("name", list(PROFILES))
def test_flat_table_round_trips(name):
    profile = PROFILES[name]
    assert type(profile).from_dict(profile.to_dict()) == profile


def test_keys_land_in_their_group():
    p = make_profile("x", mass_error=0.1, motor_time_constant_s=0.02, latency_steps=2)
    assert p.physics.mass_error == 0.1 and p.proxy.motor_time_constant_s == 0.02 and p.loop.latency_steps == 2
    assert p.with_value("noise_scale", 3.0).loop.noise_scale == 3.0
    assert p.with_value("noise_scale", 3.0).physics == p.physics
    with pytest.raises(ParamError, match="profile.x.mass_errr: unknown key"):
        make_profile("x", mass_errr=0.1)


@pytest.mark.parametrize("parameter", list(ROBUSTNESS_GRID))
def test_every_robustness_parameter_is_a_profile_key(parameter):
    severity = ROBUSTNESS_GRID[parameter][-1]
    assert PROFILES["nominal"].with_value(parameter, severity).value(parameter) == severity


@pytest.mark.parametrize("name", ROBOT_NAMES)
def test_physics_terms_compose_onto_nominal_exactly_and_never_compound(name):
    robot = robots.load(name)
    terms = PROFILES["severe"].physics
    nominal = ParamBatch.nominal(robot, 3)
    composed = terms.compose(nominal)
    # Onto nominal: exactly the profile's values (what the fixed DR ranges gave before).
    assert np.all(composed.link_mass_scale == 1 + terms.mass_error)
    assert np.all(composed.link_com_offset_m == terms.com_offset_m)
    assert np.all(composed.joint_friction_delta == terms.coulomb_friction)
    assert np.all(composed.pd_gain_scale == 1 + terms.pd_gain_error)
    assert np.all(composed.torque_limit_scale == terms.torque_limit_scale)
    # The input is untouched, so composing the same input twice gives the same world.
    assert np.all(nominal.link_mass_scale == 1.0)
    again = terms.compose(nominal)
    for field in ("link_mass_scale", "joint_damping_delta", "joint_armature_delta"):
        np.testing.assert_array_equal(getattr(again, field), getattr(composed, field))
