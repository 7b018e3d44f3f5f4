"""The Pinocchio backend's floating base and rigid contacts, and the proxy's contact terms."""

from __future__ import annotations

import math

import numpy as np
import pytest

import robots
from pipeline.sim import make_simulator
from pipeline.sim.pinocchio_backend import PinocchioSimulator
from pipeline.sim.standing import stand_height_m, stand_start, stand_targets
from pipeline.sim.terrain import TileGround
from randomization import ParamBatch, PhysicsParams
from randomization.profiles import PROFILES, make_profile
from tests.support import state_of

GO1 = robots.load("go1")


def _stand(sim, seconds: float, slope: float = 0.0, n: int = 1):
    sim.reset(stand_start(GO1, n))
    targets = np.tile(stand_targets(GO1, slope), (n, 1))
    for _ in range(round(seconds / GO1.control_dt_s)):
        sim.step(targets)
    return sim.state()


def test_foot_friction_is_per_environment():
    """Two environments on the same slope (0.3 rad, tan 0.31): mu 0.25 slides, mu 0.5 holds."""
    sim = make_simulator("pinocchio", GO1, 2)
    scale = np.array([[0.25], [0.5]]) / GO1.ground_friction * np.ones((2, len(GO1.feet)))
    params = ParamBatch.nominal(GO1, 2)
    params.foot_friction_scale[:] = scale
    sim.set_params(params)
    sim.set_ground_slope(np.full(2, 0.3))
    end = _stand(sim, 1.0, slope=0.3, n=2)
    travel = end.base.pos_w[:, 0]
    assert travel[0] > 0.2  # g (sin a - mu cos a) t^2 / 2 = 0.34 m
    assert abs(travel[1]) < 2e-3


def test_an_unconverged_solve_is_counted_not_raised():
    sim = PinocchioSimulator(GO1, 2, contact_max_iterations=1)
    start = stand_start(GO1, 2, height_offset_m=0.05)
    sim.reset(start)
    targets = np.tile(stand_targets(GO1), (2, 1))
    for _ in range(round(0.5 / GO1.control_dt_s)):
        sim.step(targets)
    assert np.all(sim.unconverged_steps > 0)
    sim.reset(start.take(np.array([0])), env_ids=[0])
    assert sim.unconverged_steps[0] == 0 and sim.unconverged_steps[1] > 0


def test_a_non_finite_state_is_counted_and_the_others_go_on():
    sim = make_simulator("pinocchio", GO1, 2)
    start = stand_start(GO1, 2)
    broken = start.joint_vel.copy()
    broken[0, 0] = np.nan
    sim.reset(type(start)(start.joint_pos, broken, start.base))
    sim.step(np.tile(stand_targets(GO1), (2, 1)))
    assert sim.unconverged_steps[0] > 0 and sim.unconverged_steps[1] == 0
    assert np.all(np.isfinite(sim.state().joint_pos[1]))


def test_a_push_changes_the_momentum_by_its_impulse():
    """Airborne, a held world force F on the trunk: the base velocity changes by (F / m + g) t."""
    sim = make_simulator("pinocchio", GO1, 1)
    pose = np.array([GO1.default_pose])
    sim.reset(state_of(GO1, pose, np.zeros_like(pose)))
    forces = np.zeros((1, len(GO1.link_names), 3))
    forces[0, GO1.link_names.index("trunk")] = [30.0, -10.0, 50.0]
    sim.apply_link_forces(forces)
    # Zero torques on every joint (a torque command): a rigid body's momentum changes by F t exactly.
    targets = np.array([GO1.default_pose])[:, GO1.actuated_index]
    steps = 10
    for _ in range(steps):
        sim.step(targets)
    t = steps * GO1.control_dt_s
    # The joints move a little under PD; the COM's velocity is what the impulse sets.
    com_velocity = _com_velocity(sim)
    expected = (forces[0, GO1.link_names.index("trunk")] / GO1.mass_kg + [0.0, 0.0, -9.81]) * t
    np.testing.assert_allclose(com_velocity, expected, atol=2e-3)


def _com_velocity(sim) -> np.ndarray:
    import pinocchio as pin

    model, data = sim.engine_model(0), sim.engine_model(0).createData()
    pin.centerOfMass(model, data, sim._q[0], sim._v[0])
    return data.vcom[0].copy()


def test_proxy_contact_terms_change_the_stance_as_they_say():
    """Compliance sinks the stance by its load x compliance, a bigger foot raises it by the radius
    error, and the trunk carries the payload (sum of normal forces = (m + payload) g)."""
    base = _stand(make_simulator("proxy", GO1, 1, PROFILES["nominal"]), 1.0).base.pos_w[0, 2]
    soft = make_profile("soft", contact_compliance_m_per_n=1e-4)
    sunk = _stand(make_simulator("proxy", GO1, 1, soft), 1.0).base.pos_w[0, 2]
    per_foot = GO1.mass_kg * 9.81 / 4
    assert base - sunk == pytest.approx(1e-4 * per_foot, rel=0.35)  # rear feet carry more than front
    bigger = make_profile("feet", foot_radius_error_m=0.005)
    raised = _stand(make_simulator("proxy", GO1, 1, bigger), 1.0).base.pos_w[0, 2]
    assert raised - base == pytest.approx(0.005, abs=5e-4)
    loaded = make_simulator("proxy", GO1, 1, make_profile("payload", payload_mass_fraction=0.5))
    _stand(loaded, 1.0)
    trunk = next(li.mass_kg for li in GO1.urdf.inertials if li.name == "trunk")
    force = loaded.foot_contacts().normal_force_n.sum()
    assert force == pytest.approx((GO1.mass_kg + 0.5 * trunk) * 9.81, rel=0.02)


def test_uneven_ground_is_fixed_per_environment_and_bounded():
    ground = TileGround(0.25, 0.02, seed=0)
    xy = np.random.default_rng(0).uniform(-2, 2, size=(3, 4, 2))
    heights = ground(xy, np.arange(3))
    assert np.all(np.abs(heights) <= 0.02) and np.unique(heights).size > 4
    np.testing.assert_array_equal(ground(xy, np.arange(3)), heights)  # the same terrain every call
    assert not np.array_equal(ground(xy, np.array([1, 2, 0])), heights)  # per environment
    profile = make_profile("rough", ground_step_height_m=0.02)
    sim = make_simulator("proxy", GO1, 4, profile)
    end = _stand(sim, 1.0, n=4)
    heights = end.base.pos_w[:, 2]
    assert np.all(np.isfinite(heights)) and np.ptp(heights) > 1e-3  # each stands on its own tiles


@pytest.mark.parametrize("profile", ["mild", "moderate", "severe"])
def test_the_proxy_runs_the_go1_at_every_profile(profile):
    """Finite and converged at every profile. The nominal-gain stand controller holds up under mild
    and moderate; under severe (PD gains -20 %, masses +20 %, torque limits x0.8, 2 cm tiles) it
    collapses and the trunk, which has no collision, sinks through the ground: a fall, which the
    locomotion task will end as one."""
    sim = make_simulator("proxy", GO1, 2, PROFILES[profile])
    end = _stand(sim, 2.0, slope=PROFILES[profile].proxy.ground_slope_rad, n=2)
    assert np.all(np.isfinite(end.joint_pos)) and np.all(np.isfinite(end.base.pos_w))
    standing = end.base.pos_w[:, 2] > 0.5 * stand_height_m(GO1)
    assert np.all(standing) if profile != "severe" else not np.any(standing)
    assert np.all(sim.unconverged_steps == 0)
    assert math.isclose(np.linalg.norm(end.base.quat_wxyz[0]), 1.0, abs_tol=1e-9)


def test_fixed_base_robots_have_no_ground():
    sim = make_simulator("pinocchio", robots.load("panda"), 1)
    assert sim.foot_contacts().normal_force_n.shape == (1, 0)
    with pytest.raises(Exception, match="no ground"):
        sim.set_ground_slope(np.zeros(1))
    assert PhysicsParams().foot_friction_scale == {}


def test_an_unconverged_solve_makes_the_episode_untrusted():
    sim = PinocchioSimulator(GO1, 2, contact_max_iterations=1)
    assert not sim.untrusted().any()
    sim.reset(stand_start(GO1, 2, height_offset_m=0.05))
    for _ in range(round(0.5 / GO1.control_dt_s)):
        sim.step(np.tile(stand_targets(GO1), (2, 1)))
    assert sim.untrusted().all()
    assert not make_simulator("mujoco", GO1, 2).untrusted().any()


@pytest.mark.parametrize("backend", ["mujoco", "pinocchio"])
def test_the_same_tiles_stand_the_go1_alike_in_mujoco_and_the_proxy(backend):
    """Both engines read one terrain per environment index: standing on it, each base's height follows
    that environment's tiles, and MuJoCo sits only its soft-contact sink (2-3 mm) below Pinocchio."""
    ground = TileGround(0.25, 0.02)
    heights = {}
    for name in (backend, "pinocchio"):
        sim = make_simulator(name, GO1, 3)
        sim.set_uneven_ground(ground)
        heights[name] = _stand(sim, 1.0, n=3).base.pos_w[:, 2]
    flat = stand_height_m(GO1)
    assert np.ptp(heights["pinocchio"]) > 2e-3  # the three terrains differ
    assert np.all(np.abs(heights["pinocchio"] - flat) < 0.03)
    sink = heights["pinocchio"] - heights[backend]
    assert np.all(sink >= -1e-6) and np.all(sink < 4e-3)
