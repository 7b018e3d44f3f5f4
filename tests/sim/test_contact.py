"""Physics of the rigid frictional point-contact step (pipeline/sim/contact.py) on a free-flyer box.

The box is one link with a box inertia and four fixed frames at its bottom corners, loaded from an
inline URDF with a free-flyer root; the ground is z = 0 or a plane tilted about the world y axis.
"""

from __future__ import annotations

import time

import numpy as np
import pinocchio as pin
import pytest

from pipeline.sim.contact import ContactState, RigidContactStep

GRAVITY_M_PER_S2 = 9.81
MASS_KG = 2.0
HALF_EXTENTS_M = (0.1, 0.075, 0.05)
CORNERS = ("corner_pp", "corner_pm", "corner_mp", "corner_mm")
DT_S = 1e-3
MU = 0.5
PENETRATION_BOUND_M = 1e-6
"""Deepest penetration allowed over a resting run: contacts are caught speculatively within their
margin, so a 5 mm drop lands on the plane, not in it (measured: ~1e-14 m)."""


def box_urdf(mass_kg: float = MASS_KG, half_extents_m: tuple[float, float, float] = HALF_EXTENTS_M) -> str:
    hx, hy, hz = half_extents_m
    ixx = mass_kg * (4 * hy**2 + 4 * hz**2) / 12
    iyy = mass_kg * (4 * hx**2 + 4 * hz**2) / 12
    izz = mass_kg * (4 * hx**2 + 4 * hy**2) / 12
    corners = ""
    for name, (sx, sy) in zip(CORNERS, [(1, 1), (1, -1), (-1, 1), (-1, -1)], strict=True):
        corners += (
            f'<link name="{name}"/><joint name="{name}_joint" type="fixed"><parent link="body"/>'
            f'<child link="{name}"/><origin xyz="{sx * hx} {sy * hy} {-hz}"/></joint>'
        )
    return (
        f'<robot name="box"><link name="body"><inertial><origin xyz="0 0 0"/><mass value="{mass_kg}"/>'
        f'<inertia ixx="{ixx}" iyy="{iyy}" izz="{izz}" ixy="0" ixz="0" iyz="0"/></inertial></link>{corners}</robot>'
    )


def sphere_urdf(mass_kg: float, radius_m: float) -> str:
    inertia = 0.4 * mass_kg * radius_m**2
    return (
        f'<robot name="ball"><link name="body"><inertial><origin xyz="0 0 0"/><mass value="{mass_kg}"/>'
        f'<inertia ixx="{inertia}" iyy="{inertia}" izz="{inertia}" ixy="0" ixz="0" iyz="0"/></inertial></link></robot>'
    )


@pytest.fixture(scope="module")
def box_model() -> pin.Model:
    model = pin.buildModelFromXML(box_urdf(), pin.JointModelFreeFlyer())
    assert model.nq == 7 and model.nv == 6
    assert np.isclose(sum(inertia.mass for inertia in model.inertias), MASS_KG)
    return model


def tilted(slope_rad: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ground normal, the box's rotation resting on it, and the downhill unit vector (world)."""
    rotation = pin.utils.rotate("y", slope_rad)
    normal = rotation[:, 2]  # (sin, 0, cos)
    downhill = np.array([np.cos(slope_rad), 0.0, -np.sin(slope_rad)])
    return normal, rotation, downhill


def box_on_plane(slope_rad: float, gap_m: float) -> np.ndarray:
    normal, rotation, _ = tilted(slope_rad)
    q = np.zeros(7)
    q[:3] = (HALF_EXTENTS_M[2] + gap_m) * normal
    q[3:7] = pin.Quaternion(rotation).coeffs()  # Pinocchio stores xyzw
    return q


def run(stepper: RigidContactStep, q: np.ndarray, duration_s: float, tau: np.ndarray | None = None):
    v = np.zeros(stepper.model.nv)
    tau = np.zeros(stepper.model.nv) if tau is None else tau
    qs, vs, results = [], [], []
    for _ in range(round(duration_s / stepper.dt)):
        q, v, result = stepper.step(q, v, tau)
        qs.append(q)
        vs.append(v)
        results.append(result)
    return np.array(qs), np.array(vs), results


@pytest.mark.parametrize("solver", ["pgs", "admm"])
def test_box_rests_on_flat_ground(box_model, solver):
    stepper = RigidContactStep(box_model, list(CORNERS), 0.0, MU, DT_S, solver=solver)
    q0 = box_on_plane(0.0, gap_m=5e-3)
    qs, vs, results = run(stepper, q0, 1.0)
    assert all(r.converged for r in results)
    weight_n = MASS_KG * GRAVITY_M_PER_S2
    last = results[-1]
    # Weight is carried by the contacts, within 1 %, and by all four of them.
    assert abs(last.total_normal_force_n - weight_n) < 0.01 * weight_n
    assert all(state is ContactState.STICKING for state in last.state)
    assert np.all(last.normal_force_n > 0.1 * weight_n / 4)
    deepest_m = -min(r.signed_distance_m.min() for r in results)
    assert deepest_m < PENETRATION_BOUND_M
    assert np.linalg.norm(qs[:, :2] - q0[:2], axis=1).max() <= 1e-3
    assert np.linalg.norm(vs[-1]) < 1e-6
    print(
        f"\n[{solver}] rest: normal force error {abs(last.total_normal_force_n - weight_n) / weight_n:.1e}, "
        f"deepest penetration {max(deepest_m, 0.0):.1e} m, drift {np.abs(qs[:, :2] - q0[:2]).max():.1e} m"
    )


def slope_run(box_model, slope_rad: float, solver: str, duration_s: float = 0.5):
    normal, _, downhill = tilted(slope_rad)
    stepper = RigidContactStep(box_model, list(CORNERS), 0.0, MU, DT_S, ground_normal=normal, solver=solver)
    qs, vs, results = run(stepper, box_on_plane(slope_rad, gap_m=0.0), duration_s)
    assert all(r.converged for r in results)
    # The free flyer's linear velocity is in the body frame: rotate it into the world.
    rotations = [pin.Quaternion(q[3:7]).matrix() for q in qs]
    speed_downhill = np.array([(R @ v[:3]) @ downhill for R, v in zip(rotations, vs, strict=True)])
    return speed_downhill, results


@pytest.mark.parametrize("solver", ["pgs", "admm"])
@pytest.mark.parametrize("fraction", [0.98, 0.995])
def test_box_sticks_below_the_friction_angle(box_model, fraction, solver):
    slope_rad = fraction * np.arctan(MU)
    speed, results = slope_run(box_model, slope_rad, solver)
    assert np.abs(speed[-100:]).max() < 1e-6
    assert all(state is ContactState.STICKING for state in results[-1].state)
    # Friction carries the weight's downhill component.
    friction_n = np.sum(results[-1].tangential_force_n, axis=0)
    assert np.isclose(np.linalg.norm(friction_n), MASS_KG * GRAVITY_M_PER_S2 * np.sin(slope_rad), rtol=1e-3)


@pytest.mark.parametrize("slope_deg", [np.degrees(1.005 * np.arctan(MU)), np.degrees(1.02 * np.arctan(MU)), 35.0])
@pytest.mark.parametrize("solver", ["pgs", "admm"])
def test_box_slides_above_the_friction_angle_at_coulomb_acceleration(box_model, slope_deg, solver):
    slope_rad = np.radians(slope_deg)
    speed, results = slope_run(box_model, slope_rad, solver)
    expected_m_per_s2 = GRAVITY_M_PER_S2 * (np.sin(slope_rad) - MU * np.cos(slope_rad))
    # Acceleration from the speed between 0.1 s and the end (past the first contact transient).
    start = round(0.1 / DT_S)
    measured_m_per_s2 = (speed[-1] - speed[start - 1]) / ((len(speed) - start) * DT_S)
    assert measured_m_per_s2 == pytest.approx(expected_m_per_s2, rel=0.03)
    assert all(state is ContactState.SLIDING for state in results[-1].state)
    print(
        f"\n[{solver}] slope {slope_deg:.3f} deg: acceleration {measured_m_per_s2:.4f} vs {expected_m_per_s2:.4f} m/s^2"
    )


def test_sphere_rolls_without_slipping_at_five_sevenths_g_sin():
    # A sphere exercises the contact radius: the contact point is r below the centre, along -n.
    # dt = 0.1 ms: at 1 ms the SE3 integration's dip into the ground, pushed out by the penetration
    # correction, speeds the roll up by 3.3 % (see the module docstring); at 0.1 ms by 0.3 %.
    mass_kg, radius_m, slope_rad, dt_s = 1.0, 0.05, np.radians(20.0), 1e-4
    model = pin.buildModelFromXML(sphere_urdf(mass_kg, radius_m), pin.JointModelFreeFlyer())
    normal, _, downhill = tilted(slope_rad)
    stepper = RigidContactStep(model, ["body"], radius_m, 0.8, dt_s, ground_normal=normal)
    q = np.zeros(7)
    q[:3] = radius_m * normal
    q[6] = 1.0  # identity quaternion, xyzw
    qs, vs, results = run(stepper, q, 0.3)
    assert all(r.converged for r in results)
    speed = np.array([(pin.Quaternion(q[3:7]).matrix() @ v[:3]) @ downhill for q, v in zip(qs, vs, strict=True)])
    start = round(0.1 / dt_s)
    measured_m_per_s2 = (speed[-1] - speed[start - 1]) / ((len(speed) - start) * dt_s)
    assert measured_m_per_s2 == pytest.approx(5.0 / 7.0 * GRAVITY_M_PER_S2 * np.sin(slope_rad), rel=0.01)
    assert results[-1].state == (ContactState.STICKING,)
    assert abs(qs[-1, :3] @ normal - radius_m) < 5e-6  # the centre stays one radius above the plane


def test_free_fall_equals_aba_integration_exactly(box_model):
    stepper = RigidContactStep(box_model, list(CORNERS), 0.0, MU, DT_S)
    rng = np.random.default_rng(0)
    q = box_on_plane(0.0, gap_m=1.0)
    q[3:7] = pin.Quaternion(pin.rpy.rpyToMatrix(*rng.uniform(-0.5, 0.5, 3))).coeffs()
    v = rng.normal(size=6) * 0.1
    tau = rng.normal(size=6)
    data = box_model.createData()
    q_ref, v_ref = q.copy(), v.copy()
    for _ in range(200):
        q, v, result = stepper.step(q, v, tau)
        v_ref = v_ref + DT_S * pin.aba(box_model, data, q_ref, v_ref, tau)
        q_ref = pin.integrate(box_model, q_ref, v_ref * DT_S)
        assert result.state == (ContactState.INACTIVE,) * 4
        assert result.iterations == 0 and result.converged
        assert np.all(result.normal_force_n == 0.0)
    np.testing.assert_array_equal(q, q_ref)
    np.testing.assert_array_equal(v, v_ref)


@pytest.mark.parametrize("solver", ["pgs", "admm"])
def test_unconverged_solve_is_reported(box_model, solver):
    # A cold-started box on a 20 deg plane under a 500 N push down and a sideways push and torque:
    # one iteration cannot resolve four coupled contacts; the default budget does (PGS 36, ADMM 20).
    normal, _, _ = tilted(np.radians(20.0))
    q = box_on_plane(np.radians(20.0), gap_m=0.0)
    v = np.zeros(6)
    tau = np.array([50.0, 0.0, -500.0, 5.0, 3.0, 0.0])
    for max_iterations, expect in [(1, False), (1000, True)]:
        stepper = RigidContactStep(
            box_model, list(CORNERS), 0.0, MU, DT_S, ground_normal=normal, solver=solver, max_iterations=max_iterations
        )
        _, _, result = stepper.step(q, v, tau)
        assert result.converged is expect
        # On a spent budget the solver reports max_iterations + 1.
        assert result.iterations <= max_iterations + 1
    # The converged answer is in the friction cone and carries the push.
    assert np.all(result.normal_force_n >= 0.0)
    assert np.all(np.linalg.norm(result.tangential_force_n, axis=1) <= MU * result.normal_force_n * (1 + 1e-6))
    assert result.total_normal_force_n > 500.0 * normal[2]


def test_cost_per_step_with_four_contacts(box_model):
    stepper = RigidContactStep(box_model, list(CORNERS), 0.0, MU, DT_S)
    q, v, tau = box_on_plane(0.0, gap_m=0.0), np.zeros(6), np.zeros(6)
    for _ in range(50):
        q, v, _ = stepper.step(q, v, tau)
    steps = 1000
    start = time.perf_counter()
    for _ in range(steps):
        q, v, result = stepper.step(q, v, tau)
    us_per_step = (time.perf_counter() - start) / steps * 1e6
    assert all(state is ContactState.STICKING for state in result.state)
    print(f"\ncost: {us_per_step:.1f} us per step with 4 active contacts (PGS, warm-started)")
    assert us_per_step < 5000  # a gross-regression guard only; the number is what is reported


def test_penetration_is_pushed_out_with_the_stated_time_constant(box_model):
    # Started 2 mm inside the ground: the correction b_n = phi / tau makes the post-step normal speed at
    # least -phi / tau (exactly that on the first step, from rest). The inequality does not take the
    # momentum back, so the box pops out sooner than exp(-t / tau) and hops slightly (measured 0.14 mm).
    tau_s = 0.01
    stepper = RigidContactStep(box_model, list(CORNERS), 0.0, MU, DT_S, penetration_time_constant_s=tau_s)
    _, _, results = run(stepper, box_on_plane(0.0, gap_m=-2e-3), 0.1)
    distance_m = np.array([r.signed_distance_m.min() for r in results])
    assert distance_m[1] == pytest.approx(-2e-3 * (1 - DT_S / tau_s), rel=1e-9)
    assert np.argmax(distance_m >= -1e-9) <= round(2 * tau_s / DT_S)  # out within 2 tau
    assert distance_m.max() < 0.2e-3  # a hop of a fraction of the penetration, not a launch
    assert np.abs(distance_m[-20:]).max() < 1e-9  # and back at rest on the surface
    assert all(r.converged for r in results)
