"""Joint limits in every engine, and the proxy's torque-speed limit: a motor brakes at any speed,
and a joint never runs away."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

import robots
from pipeline.sim import JointState, make_simulator
from randomization.profiles import PROFILES, make_profile
from tests.support import ROBOT_NAMES, state_of

# --- the torque-speed limit


@pytest.mark.parametrize(
    ("speed", "command", "applied"),
    [
        # Above the zero-torque speed v0 = 20 m/s (torque_speed_limit 1 x the slider's URDF 20 m/s):
        (30.0, -30.0, -30.0),  # braking: the full saturation limit
        (-30.0, 30.0, 30.0),  # braking the other way
        (30.0, 30.0, -15.0),  # driving: cut to the line 30 (1 - 30 / 20), a braking -15 N (back-EMF)
        (30.0, 0.0, -15.0),  # no command either: the motor brakes on its own above v0
        # Below v0:
        (10.0, 30.0, 15.0),  # driving: cut to the line 30 (1 - 10 / 20)
        (10.0, -30.0, -30.0),  # braking: the full saturation limit
        (10.0, 5.0, 5.0),  # within the line: untouched
    ],
)
def test_the_torque_speed_limit_cuts_driving_torque_and_never_braking(speed, command, applied):
    """One physics step of the proxy (torque-speed limit only) equals one Pinocchio step at the
    force a voltage-limited motor applies: T (1 - |v| / v0) at most along the motion, the full
    saturation T against it. Catches the limit that capped both directions by clip(1 - |v| / v0, 0, 1)
    (HEAD): above v0 it applied no torque at all, not even to brake (0 instead of -30 N), and below
    it halved braking as well as driving (the two cases within the line pass on HEAD too)."""
    robot = robots.load("cartpole")
    start = JointState(np.array([[0.0, np.pi]]), np.array([[speed, 0.0]]))
    proxy = make_simulator("proxy", robot, 1, make_profile("curve", torque_speed_limit=1.0))
    reference = make_simulator("pinocchio", robot, 1)
    for sim, force in ((proxy, command), (reference, applied)):
        sim.reset(start)
        sim.step(np.array([[force]]), n_substeps=1)
    np.testing.assert_allclose(proxy.state().joint_vel, reference.state().joint_vel, rtol=0, atol=1e-12)


def _panda_peak_speed_ratio(profile, target: np.ndarray, seconds: float = 2.0) -> np.ndarray:
    """Per joint: the largest |v| / URDF velocity limit over ``seconds`` of a constant PD target."""
    robot = robots.load("panda")
    sim = make_simulator("proxy", robot, 1, profile)
    sim.reset(JointState(np.array([robot.default_pose]), np.zeros((1, robot.n_joints))))
    limit = np.array([j.velocity_limit for j in robot.joints])
    peak = np.zeros(robot.n_joints)
    for _ in range(round(seconds / robot.control_dt_s)):
        sim.step(target[None])
        peak = np.maximum(peak, np.abs(sim.state().joint_vel[0]) / limit)
    return peak


def _targets(kind: str) -> np.ndarray:
    robot = robots.load("panda")
    q0 = np.array(robot.default_pose)
    if kind == "+0.3 rad":
        return q0 + 0.3
    # What the reach contract commands for actions of +-1 on every joint: default +- 1 rad,
    # clipped to the joint limits (policy_io.PolicyContract.command).
    lower, upper = robot.position_limits()
    return np.clip(q0 + (1.0 if kind == "+1 rad" else -1.0), lower, upper)


@pytest.mark.parametrize("kind", ["+0.3 rad", "+1 rad", "-1 rad"])
@pytest.mark.parametrize("profile", ["moderate", "severe"])
def test_panda_joints_do_not_run_away_under_the_torque_speed_limit(profile, kind):
    """The Panda held at a constant PD target (default pose + 0.3 rad, and the policy's extremes
    +-1 rad) under the moderate and severe profiles for 2 s: (1) no joint is faster than in the
    same world without the torque-speed limit, and (2) none passes twice its zero-torque speed,
    where its own motor brakes at the full saturation limit whatever it is commanded.
    Catches the limit that removed braking (HEAD): joints ran away to 13-45x their URDF velocity
    limit (moderate, +-1 rad) and 15-19x (severe, every target), against 1.6-7x without any limit
    (moderate at +0.3 rad, where no joint passes the zero-torque speed, passes on HEAD too).

    The acceptance figure, max |v| / URDF velocity limit, is printed (pytest -s) and, at the probe
    that found the run-away (a constant +0.3 rad target), must stay below 1.5 (3): measured moderate
    1.34 (joint 7, its 10 ms motor lag overshooting up to the 1.25x zero-torque speed), severe 1.07.
    With moderate's former zero-torque speed of 2x the URDF limit it was 1.72 (fails (3)). For the
    policy's extremes (+-1 rad on every joint at once) gravity and the arm's coupling carry joints
    past their own motor's zero-torque speed, where the back-EMF brakes only in proportion
    (moderate 1.6-1.8x, severe 1.4-1.6x): asserted by (2) only."""
    world = PROFILES[profile]
    unlimited = replace(world, proxy=replace(world.proxy, torque_speed_limit=0.0))
    target = _targets(kind)
    limited_peak = _panda_peak_speed_ratio(world, target)
    unlimited_peak = _panda_peak_speed_ratio(unlimited, target)
    zero_torque_speed = world.proxy.torque_speed_limit  # in multiples of the URDF velocity limit
    print(
        f"\n{profile:9s} target {kind:9s} max |v|/limit {limited_peak.max():.2f} "
        f"(per joint {np.round(limited_peak, 2).tolist()}; without the torque-speed limit {unlimited_peak.max():.2f})"
    )
    assert limited_peak.max() <= 1.02 * unlimited_peak.max()
    assert np.all(limited_peak < 2.0 * zero_torque_speed), limited_peak
    if kind == "+0.3 rad":
        assert limited_peak.max() < 1.5, limited_peak


# --- joint limits


def _pressed_joint(robot: robots.Robot) -> tuple[int, float, float] | None:
    """(canonical index, limit, side) of the first actuated joint with a finite limit, pressed toward
    the limit nearer its default pose; None when no actuated joint has one."""
    lower, upper = robot.position_limits()
    q0 = np.array(robot.default_pose)
    for k in robot.actuated_index:
        sides = [(abs(q0[k] - lim), lim, side) for lim, side in ((lower[k], -1.0), (upper[k], 1.0)) if np.isfinite(lim)]
        if sides:
            _, lim, side = min(sides)
            return int(k), float(lim), side
    return None


PENETRATION = {"mujoco": 0.1, "pybullet": 5e-2, "pinocchio": 1e-9, "proxy": 1e-9}
"""How far past its limit a hard-pushed joint may go, rad or m: MuJoCo's soft limit yields (measured
0.057 rad on the Panda's joint 4, 0.067 m on the cart-pole's slider), PyBullet's ERP-corrected one
less (5e-3, 8e-3 there), the Pinocchio backend's rigid one not at all (it lands on the limit exactly).
PyBullet's limit exists only while the joint is at or past it: a joint that ERP pushed back a hair
inside gets one step without it, and a saturated torque carries it h^2 tau M^-1 past: on the Go1's
light legs 0.027 rad (hip) to 0.043 rad (calf), recurring every few control steps."""


@pytest.mark.parametrize("backend", list(PENETRATION))
@pytest.mark.parametrize("name", ROBOT_NAMES)
def test_every_backend_holds_a_joint_pushed_into_its_limit(name, backend):
    """A joint driven hard into its limit for 1 s (PD target 0.5 past it; or 2/3 of the torque limit
    toward it) reaches the limit and stays within PENETRATION of it; the rigid backends hold it
    exactly on it with no velocity into it. Catches joint limits missing from Pinocchio and the proxy
    (HEAD): the Panda's joint 4 went 0.58 rad past -3.07, the cart 31 m past its 3 m rail end."""
    robot = robots.load(name)
    pressed = _pressed_joint(robot)
    if pressed is None:
        pytest.skip(f"{name} has no actuated joint with a position limit")
    joint, limit, side = pressed
    idx = robot.actuated_index
    q0 = np.array(robot.default_pose)
    if robot.actuator_kind == "pd":
        command = q0[idx].copy()
        command[list(idx).index(joint)] = limit + side * 0.5
    else:
        command = np.zeros(len(idx))
        command[list(idx).index(joint)] = side * 2.0 / 3.0 * robot.torque_limit[list(idx).index(joint)]
    sim = make_simulator(backend, robot, 1)
    sim.reset(state_of(robot, q0[None], np.zeros((1, robot.n_joints))))  # a legged robot lands on its feet
    depth, last = [], None
    for _ in range(round(1.0 / robot.control_dt_s)):
        sim.step(command[None])
        last = sim.state()
        depth.append(side * (last.joint_pos[0, joint] - limit))
    sim.close()
    assert max(depth) > -1e-3, f"{robot.joint_names[joint]} never reached its limit"
    assert max(depth) <= PENETRATION[backend], f"{max(depth):.3g} past the limit"
    if PENETRATION[backend] < 1e-6:
        assert last.joint_pos[0, joint] == pytest.approx(limit, abs=1e-12)
        assert side * last.joint_vel[0, joint] <= 0.0


@pytest.mark.parametrize("backend", ["pinocchio", "proxy"])
def test_a_rigid_stop_passes_its_impulse_through_the_inertia(backend):
    """The cart hits its rail end at 5 m/s with the pole hanging at rest: the stop is inelastic (the
    cart ends on the limit, at rest) and its impulse acts on the slider alone, so the momentum
    conjugate to the hinge, (M v)_hinge, is what it was and the pole swings at -p / M_hinge,hinge
    (-7.5 rad/s). Catches a stop that zeroes the joint's velocity without coupling it through M
    (the pole would stay at rest) or no stop at all (HEAD: the cart passes the limit)."""
    robot = robots.load("cartpole")
    start = JointState(np.array([[3.0 - 0.004, np.pi]]), np.array([[5.0, 0.0]]))
    sim = make_simulator(backend, robot, 1)
    sim.reset(start)
    momentum = (sim.joint_inertia(start.joint_pos[0]) @ start.joint_vel[0])[1]
    sim.step(np.zeros((1, 1)), n_substeps=1)  # reaches 3.006 m unstopped: the limit acts in this step
    after = sim.state()
    assert after.joint_pos[0, 0] == 3.0 and after.joint_vel[0, 0] == 0.0
    # One step of gravity and hinge damping moves the momentum by ~1e-4 relative.
    assert (sim.joint_inertia(after.joint_pos[0]) @ after.joint_vel[0])[1] == pytest.approx(momentum, rel=2e-3)
    assert after.joint_vel[0, 1] < -7.0
