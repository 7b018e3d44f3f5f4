"""The PyBullet backend's floating base and ground contact (the Go1), each against an independent
expectation: the URDF's own COM lever and inertia, Pinocchio's free-flyer dynamics, free fall, the
static balance of a standing robot, and rigid Coulomb friction on a slope."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pybullet as pb
import pytest

import robots
from pipeline.sim import UnsupportedParamError, make_simulator
from pipeline.sim.base import BASE_DOFS, BaseState, JointState, gravity_in_plane
from pipeline.sim.conformance import airborne_states
from pipeline.sim.standing import stand_height_m, stand_start, stand_targets
from randomization import ParamBatch, PhysicsParams

G = 9.81


@pytest.fixture(scope="module")
def go1() -> robots.Robot:
    return robots.load("go1")


@pytest.fixture
def sim_of():
    """make_simulator('pybullet', ...) whose clients are closed after the test."""
    made = []

    def make(robot, n=1):
        made.append(make_simulator("pybullet", robot, n))
        return made[-1]

    yield make
    for sim in made:
        sim.close()


class _Pin:
    """The robot's free-flyer Pinocchio model, with the canonical <-> Pinocchio state mapping:
    q = [x y z, qx qy qz qw, joints], v = [linear, angular] both in base axes, then joints."""

    def __init__(self, robot: robots.Robot):
        self.robot = robot
        self.model = pin.buildModelFromXML(robot.urdf.physics_urdf, pin.JointModelFreeFlyer())
        self.data = self.model.createData()
        self.qi = np.array([self.model.idx_qs[self.model.getJointId(n)] for n in robot.joint_names])
        self.vi = np.array([self.model.idx_vs[self.model.getJointId(n)] for n in robot.joint_names])

    def qv(self, state: JointState, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        b = state.base
        w, x, y, z = b.quat_wxyz[i]
        rot = pin.Quaternion(w, x, y, z).toRotationMatrix()
        q, v = np.zeros(self.model.nq), np.zeros(self.model.nv)
        q[:3], q[3:7], q[self.qi] = b.pos_w[i], [x, y, z, w], state.joint_pos[i]
        v[:3], v[3:6], v[self.vi] = rot.T @ b.lin_vel_w[i], b.ang_vel_b[i], state.joint_vel[i]
        return q, v, rot

    def momentum(self, state: JointState, i: int) -> np.ndarray:
        """Total linear momentum (kg m/s, world) of environment i."""
        q, v, _ = self.qv(state, i)
        pin.centerOfMass(self.model, self.data, q, v)
        return pin.computeTotalMass(self.model) * self.data.vcom[0]


def _no_joint_friction(robot: robots.Robot, n: int) -> ParamBatch:
    """Joint Coulomb friction off (Pinocchio's aba has none; it is set-valued, not a torque)."""
    return ParamBatch.from_params(
        robot, PhysicsParams(joint_friction_delta={j.name: -j.friction for j in robot.joints}), n
    )


def _hold_pose(robot: robots.Robot, n: int) -> np.ndarray:
    return np.tile(np.array(robot.default_pose)[robot.actuated_index], (n, 1))


# --- the base state


def test_base_state_round_trips_through_the_offset_com_frame(go1, sim_of):
    """reset then state gives the canonical base state back, and what PyBullet holds is the trunk's
    COM frame computed from the URDF alone: COM position p + R c (c = 22 mm ahead of the trunk origin),
    COM velocity v + w x (R c), world angular velocity R w_b, and an orientation whose axes are the
    principal axes of the URDF's (non-diagonal) trunk inertia. Catches a backend that hands PyBullet's
    COM pose through as the base pose (off by 22 mm), drops the w x r term or the inertial rotation."""
    n = 8
    sim = sim_of(go1, n)
    state = airborne_states(go1, n, np.random.default_rng(0))
    sim.reset(state)
    back = sim.state()
    for field in ("pos_w", "quat_wxyz", "lin_vel_w", "ang_vel_b"):
        np.testing.assert_allclose(getattr(back.base, field), getattr(state.base, field), atol=1e-12, err_msg=field)
    np.testing.assert_array_equal(back.joint_pos, state.joint_pos)

    trunk = next(li for li in go1.urdf.inertials if li.name == go1.base_link)
    com = np.array(trunk.com_m)
    assert np.linalg.norm(com) > 0.02  # the offset under test
    inertia = np.array(trunk.inertia_com_kgm2)
    assert np.abs(inertia - np.diag(np.diag(inertia))).max() > 1e-4  # not diagonal: PyBullet rotates it
    for i, body in enumerate(sim.bodies):
        rot = pin.Quaternion(*state.base.quat_wxyz[i]).toRotationMatrix()
        w = rot @ state.base.ang_vel_b[i]
        pos, quat_xyzw = sim.client.getBasePositionAndOrientation(body)
        vel, omega = sim.client.getBaseVelocity(body)
        # Each copy stands at its own grid point of the shared world (ENV_SPACING_M apart).
        np.testing.assert_allclose(pos, state.base.pos_w[i] + sim._offset_w[i] + rot @ com, atol=1e-12)
        np.testing.assert_allclose(vel, state.base.lin_vel_w[i] + np.cross(w, rot @ com), atol=1e-12)
        np.testing.assert_allclose(omega, w, atol=1e-12)
        principal = rot.T @ np.array(pb.getMatrixFromQuaternion(quat_xyzw)).reshape(3, 3)
        diagonal = principal.T @ inertia @ principal
        assert np.abs(diagonal - np.diag(np.diag(diagonal))).max() < 1e-9


def test_the_base_quaternion_runs_on_continuously_past_half_a_turn(go1, sim_of):
    """Spinning about z at one turn per second for 0.75 s (270 degrees), the quaternion keeps its sign
    from step to step and ends near (cos 135, 0, 0, sin 135), w < 0, as a free joint's integrates.
    PyBullet hands orientations back through a rotation matrix (sign lost): read raw, it would jump to
    the other hemisphere at 180 degrees."""
    sim = sim_of(go1, 1)
    spin = BaseState(
        np.array([[0.0, 0.0, 10.0]]),
        np.array([[1.0, 0.0, 0.0, 0.0]]),
        np.zeros((1, 3)),
        np.array([[0.0, 0.0, 2 * np.pi]]),
    )
    sim.reset(JointState(np.array([go1.default_pose]), np.zeros((1, go1.n_joints)), spin))
    previous = spin.quat_wxyz[0]
    for _ in range(round(0.75 / go1.control_dt_s)):
        sim.step(_hold_pose(go1, 1))
        quat = sim.state().base.quat_wxyz[0]
        assert quat @ previous > 0.9
        previous = quat
    angle = 2 * np.arctan2(previous[3], previous[0])
    assert previous[0] < 0 and angle == pytest.approx(1.5 * np.pi, abs=0.1)  # measured 4.763: the legs swing out


def test_free_fall_accelerates_the_base_at_g_and_leaves_the_rest_alone(go1, sim_of):
    """At rest with zero torque, forward_dynamics is (0, 0, -g) for the base, nothing else -- also with
    the feet on (and in) the ground, where contacts are bypassed -- and leaves the state as it was.
    Stepped for 0.5 s, the fall is exactly semi-implicit Euler's at g: a base with PyBullet's default
    0.04 damping ends at 4.707 m/s instead of 4.905 (measured)."""
    sim = sim_of(go1, 3)
    start = JointState(
        np.tile(go1.default_pose, (3, 1)),
        np.zeros((3, go1.n_joints)),
        BaseState.at_rest(np.array([[0.0, 0.0, 5.0], [1.0, 2.0, stand_height_m(go1)], [0.0, 0.0, 0.1]])),
    )
    sim.reset(start)
    before = sim.state()
    acc = sim.forward_dynamics(start, np.zeros((3, go1.n_joints)))
    expected = np.zeros((3, BASE_DOFS + go1.n_joints))
    expected[:, 2] = -G
    np.testing.assert_allclose(acc, expected, atol=1e-9)
    after = sim.state()
    np.testing.assert_array_equal(after.joint_pos, before.joint_pos)
    for field in ("pos_w", "quat_wxyz", "lin_vel_w", "ang_vel_b"):
        np.testing.assert_array_equal(getattr(after.base, field), getattr(before.base, field))

    sim = sim_of(go1, 1)
    sim.reset(start.take(np.array([0])))
    steps = 0
    for _ in range(25):
        sim.step(_hold_pose(go1, 1))
        steps += go1.decimation
    h, s = go1.timestep_s, sim.state()
    np.testing.assert_allclose(s.base.lin_vel_w[0], [0.0, 0.0, -G * steps * h], atol=1e-9)
    np.testing.assert_allclose(s.base.pos_w[0], [0.0, 0.0, 5.0 - G * h * h * steps * (steps + 1) / 2], atol=1e-9)
    np.testing.assert_allclose(s.base.ang_vel_b[0], 0.0, atol=1e-9)
    np.testing.assert_allclose(s.joint_vel[0], 0.0, atol=1e-9)
    assert not sim.foot_contacts().in_contact.any()


def test_forward_dynamics_matches_pinocchio_at_random_moving_states(go1, sim_of):
    """Base and joint accelerations at random orientations, twists (2 rad/s) and joint speeds under
    random torques equal Pinocchio's aba on the free-flyer model, converted: Pinocchio's v is [linear,
    angular] in base axes and its linear acceleration is not d/dt of the world velocity, which is
    R (a_lin + w x v_lin). Measured agreement ~1e-9 relative. Catches any frame mix-up of the twist
    (the Coriolis terms of a spinning base are large) and a missing lever-arm term."""
    n = 16
    rng = np.random.default_rng(1)
    state = airborne_states(go1, n, rng)
    torque = rng.uniform(-0.2, 0.2, size=(n, go1.n_joints)) * np.array(go1.torque_limit)
    sim = sim_of(go1, n)
    sim.set_params(_no_joint_friction(go1, n))
    acc = sim.forward_dynamics(state, torque)
    assert acc.shape == (n, BASE_DOFS + go1.n_joints)

    ref = _Pin(go1)
    damping = np.array([j.damping for j in go1.joints])  # PyBullet's is ours, explicit: -D qd
    expected = np.empty_like(acc)
    for i in range(n):
        q, v, rot = ref.qv(state, i)
        tau = np.zeros(ref.model.nv)
        tau[ref.vi] = torque[i] - damping * state.joint_vel[i]
        a = pin.aba(ref.model, ref.data, q, v, tau)
        expected[i, :3] = rot @ (a[:3] + np.cross(v[3:6], v[:3]))
        expected[i, 3:6] = a[3:6]
        expected[i, 6:] = a[ref.vi]
    scale = np.maximum(np.abs(expected).max(axis=1, keepdims=True), 1.0)
    assert np.abs(acc - expected).max() / scale.min() < 1e-6, np.abs(acc - expected).max(axis=1)


def test_an_airborne_rollout_tracks_pinocchio(go1, sim_of):
    """10 physics steps under fixed joint torques, state read back canonically each time, against
    Pinocchio's semi-implicit Euler at the same step: joints, orientation and body angular velocity
    agree to ~1e-10 (measured), the base's position and linear velocity to the integrators'
    difference (Pinocchio steps its base velocity in base axes, so gravity turns with the base within a
    step; Bullet steps the COM in world axes: 5e-3 m/s after 0.1 s, and 2e-4 against a 20x finer
    Pinocchio step)."""
    n = 3
    rng = np.random.default_rng(2)
    state = airborne_states(go1, n, rng, speed=0.5)
    torque = rng.uniform(-0.2, 0.2, size=(n, go1.n_joints))
    sim = sim_of(go1, n)
    sim.set_params(_no_joint_friction(go1, n))
    sim.reset(state)
    ref = _Pin(go1)
    damping = np.array([j.damping for j in go1.joints])
    h = go1.timestep_s
    qv = [ref.qv(state, i)[:2] for i in range(n)]
    for _ in range(10):
        sim._apply_joint_torque(torque, sim.state().joint_vel)  # raw torques, as forward_dynamics
        sim.client.stepSimulation()
        for i, (q, v) in enumerate(qv):
            tau = np.zeros(ref.model.nv)
            tau[ref.vi] = torque[i] - damping * v[ref.vi]
            v = v + h * pin.aba(ref.model, ref.data, q, v, tau)
            qv[i] = (pin.integrate(ref.model, q, h * v), v)
    s = sim.state()
    for i, (q, v) in enumerate(qv):
        np.testing.assert_allclose(s.joint_pos[i], q[ref.qi], atol=1e-8)
        np.testing.assert_allclose(s.joint_vel[i], v[ref.vi], atol=1e-7)
        np.testing.assert_allclose(s.base.ang_vel_b[i], v[3:6], atol=1e-8)
        np.testing.assert_allclose(s.base.quat_wxyz[i], [q[6], *q[3:6]], atol=1e-9)
        np.testing.assert_allclose(s.base.pos_w[i], q[:3], atol=1e-3)
        rot = pin.Quaternion(q[6], *q[3:6]).toRotationMatrix()
        np.testing.assert_allclose(s.base.lin_vel_w[i], rot @ v[:3], atol=1e-2)


# --- ground contact


def test_standing_the_feet_carry_the_weight_and_the_stance_holds(go1, sim_of):
    """Started in the stand pose with the lowest foot just touching (height from forward kinematics)
    and held 2 s by PD with the static feedforward (standing.stand_targets): the four feet carry
    m g within 1 % (measured 3e-6), the base drifts at most 1 cm (measured 0.36 mm) and sinks at most
    1 mm (measured 0.42 mm), every foot is in contact, and only feet touch the plane."""
    n = 2
    sim = sim_of(go1, n)
    start = stand_start(go1, n)
    sim.reset(start)
    assert not sim.foot_contacts().in_contact.any()  # no physics step yet
    targets = np.tile(stand_targets(go1), (n, 1))
    loads = []
    for _ in range(round(2.0 / go1.control_dt_s)):
        sim.step(targets)
        loads.append(sim.foot_contacts().normal_force_n.sum(axis=1))
    contacts = sim.foot_contacts()
    assert contacts.normal_force_n.shape == (n, len(go1.feet))
    assert contacts.in_contact.all()
    weight = go1.mass_kg * G
    np.testing.assert_allclose(np.mean(loads[-10:], axis=0), weight, rtol=0.01)
    end = sim.state().base
    assert np.linalg.norm(end.pos_w[:, :2] - start.base.pos_w[:, :2], axis=1).max() <= 0.01
    assert np.abs(end.pos_w[:, 2] - start.base.pos_w[:, 2]).max() <= 1e-3
    feet = set(sim._feet)
    for body in sim.bodies:
        points = sim.client.getContactPoints(bodyA=body)
        assert points and all(p[2] == sim.plane and p[3] in feet for p in points)
    # Coulomb friction only: no restitution, rolling or spinning friction on either side of a contact.
    for body, link in [(sim.plane, -1), *((b, f) for b in sim.bodies for f in sim._feet)]:
        info = sim.client.getDynamicsInfo(body, link)
        friction, restitution, rolling, spinning = info[1], info[5], info[6], info[7]
        assert restitution == rolling == spinning == 0.0
        assert friction == (1.0 if body == sim.plane else go1.ground_friction)


def test_the_copies_of_the_robot_never_touch_each_other(go1, sim_of):
    """Three environments standing in the very same place (their bodies overlap entirely) step exactly
    as a lone one does, and no contact point joins two robots."""
    together, alone = sim_of(go1, 3), sim_of(go1, 1)
    together.reset(stand_start(go1, 3))
    alone.reset(stand_start(go1, 1))
    targets = stand_targets(go1)[None]
    for _ in range(25):
        together.step(np.repeat(targets, 3, axis=0))
        alone.step(targets)
    a, b = together.state(), alone.state()
    for i in range(3):
        np.testing.assert_allclose(a.joint_pos[i], b.joint_pos[0], atol=1e-12)
        np.testing.assert_allclose(a.base.pos_w[i], b.base.pos_w[0], atol=1e-12)
    bodies = together.bodies
    for i, first in enumerate(bodies):
        for second in bodies[i + 1 :]:
            assert not together.client.getContactPoints(bodyA=first, bodyB=second)


def test_only_the_feet_touch_the_ground(go1, sim_of):
    """Upside down with its trunk, hips and thighs through the plane (feet up), the robot falls freely:
    exactly g, no contact. Catches trunk or leg collision shapes left active against the ground."""
    sim = sim_of(go1, 1)
    upside_down = BaseState(
        np.array([[0.0, 0.0, 0.05]]), np.array([[0.0, 1.0, 0.0, 0.0]]), np.zeros((1, 3)), np.zeros((1, 3))
    )
    sim.reset(JointState(np.array([go1.default_pose]), np.zeros((1, go1.n_joints)), upside_down))
    for _ in range(10):  # 0.2 s: 0.2 m of fall, the feet (0.27 m above the trunk) stay above the plane
        sim.step(_hold_pose(go1, 1))
    steps, h = 10 * go1.decimation, go1.timestep_s
    np.testing.assert_allclose(sim.state().base.lin_vel_w[0], [0.0, 0.0, -G * steps * h], atol=1e-9)
    assert not sim.client.getContactPoints(bodyA=sim.bodies[0])
    assert not sim.foot_contacts().in_contact.any()


def _slope_targets(robot: robots.Robot, slope_rad: float) -> np.ndarray:
    """PD targets holding the stand pose on a slope with every foot at the same tangential/normal
    ratio tan(slope): foot forces (-tan(a) n_i, y_i, n_i) at the contact points (the bottoms of the
    spheres), the minimum-norm (n, y) that balances the base, then tau = g_j - J_j^T f."""
    ref = _Pin(robot)
    model, data = ref.model, ref.data
    model.gravity.linear = gravity_in_plane(np.array([slope_rad]))[0]
    q = pin.neutral(model)
    q[2], q[ref.qi] = stand_height_m(robot), robot.default_pose
    gravity = pin.computeGeneralizedGravity(model, data, q)
    pin.computeJointJacobians(model, data, q)
    pin.updateFramePlacements(model, data)
    rows = []
    for foot in robot.feet:
        fid = model.getFrameId(foot.link)
        jac = pin.getFrameJacobian(model, data, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        lever = data.oMf[fid].rotation @ np.array(foot.centre_m) - np.array([0.0, 0.0, foot.radius_m])
        rows.append(jac[:3] - pin.skew(lever) @ jac[3:])  # the contact point's velocity
    jac = np.vstack(rows)
    feet = len(robot.feet)
    basis = np.zeros((3 * feet, 2 * feet))
    for i in range(feet):
        basis[3 * i, i], basis[3 * i + 2, i], basis[3 * i + 1, feet + i] = -math.tan(slope_rad), 1.0, 1.0
    forces = basis @ np.linalg.lstsq(jac[:, :6].T @ basis, gravity[:6], rcond=None)[0]
    torque = (gravity - jac.T @ forces)[ref.vi]
    idx = robot.actuated_index
    return np.array(robot.default_pose)[idx] + torque[idx] / np.array(robot.kp)


def _slide_m(robot, sim_of, mu: float, slope_rad: float, seconds: float = 1.5) -> float:
    sim = sim_of(robot, 1)
    sim.set_params(
        ParamBatch.from_params(robot, PhysicsParams(foot_friction_scale=dict.fromkeys(robot.foot_names, mu)), 1)
    )
    for foot in sim._feet:
        assert sim.client.getDynamicsInfo(sim.bodies[0], foot)[1] == pytest.approx(mu * robot.ground_friction)
    sim.set_ground_slope(np.array([slope_rad]))
    start = stand_start(robot, 1)
    sim.reset(start)
    targets = _slope_targets(robot, slope_rad)[None]
    for _ in range(round(seconds / robot.control_dt_s)):
        sim.step(targets)
    return float(sim.state().base.pos_w[0, 0] - start.base.pos_w[0, 0])


def test_foot_friction_sets_the_coulomb_onset_of_sliding(go1, sim_of):
    """With foot_friction_scale 0.4 (mu = 0.4 against the plane's 1), a balanced stance holds at
    0.95 atan(mu) (measured -0.3 mm, what the flat ground gives) and slides at 1.05 atan(mu) as far as
    rigid Coulomb friction g (sin a - mu cos a) t^2 / 2 says (measured 227 mm against 226; 91 against
    90 at 1.02 atan(mu)); with scale 0.6 the same steeper slope holds. Catches a friction coefficient that is
    not the product of the bodies' (or not applied per foot), and rolling or spinning friction left on."""
    onset = math.atan(0.4)
    assert abs(_slide_m(go1, sim_of, 0.4, 0.95 * onset)) < 2e-3
    slope = 1.05 * onset
    slid = _slide_m(go1, sim_of, 0.4, slope)
    coulomb = G * (math.sin(slope) - 0.4 * math.cos(slope)) * 1.5**2 / 2
    assert slid == pytest.approx(coulomb, rel=0.03)
    assert abs(_slide_m(go1, sim_of, 0.6, slope)) < 2e-3


def test_one_slope_for_all_environments_and_gravity_tilted_with_it(go1, sim_of):
    sim = sim_of(go1, 2)
    sim.set_ground_slope(np.array([0.2, 0.2]))
    at_rest = JointState(
        np.tile(go1.default_pose, (2, 1)), np.zeros((2, go1.n_joints)), BaseState.at_rest(np.tile([0, 0, 5.0], (2, 1)))
    )
    acc = sim.forward_dynamics(at_rest, np.zeros((2, go1.n_joints)))
    np.testing.assert_allclose(acc[:, :3], gravity_in_plane(np.array([0.2, 0.2])), atol=1e-9)
    with pytest.raises(UnsupportedParamError, match="one gravity"):
        sim.set_ground_slope(np.array([0.1, 0.2]))
    with pytest.raises(UnsupportedParamError, match="tilt the ground"):
        sim_of(robots.load("cartpole"), 1).set_ground_slope(np.array([0.1]))


def test_a_push_moves_the_floating_robot_by_its_impulse(go1, sim_of):
    """A world force on a link, held for two control steps (until replaced by zeros), changes the total
    momentum (Pinocchio's, from the canonical state) by F t; the unpushed environment beside it falls
    with m g t. Within 1e-3 of F t: the momentum is read at the end configuration (measured 2e-4)."""
    sim = sim_of(go1, 2)
    sim.reset(
        JointState(
            np.tile(go1.default_pose, (2, 1)), np.zeros((2, 12)), BaseState.at_rest(np.tile([0, 0, 5.0], (2, 1)))
        )
    )
    ref = _Pin(go1)
    before = [ref.momentum(sim.state(), i) for i in range(2)]
    force = np.zeros((2, len(go1.link_names), 3))
    force[0, go1.link_names.index("FR_hip")] = [30.0, -20.0, 10.0]
    sim.apply_link_forces(force)
    for _ in range(2):
        sim.step(_hold_pose(go1, 2))
    sim.apply_link_forces(np.zeros_like(force))
    sim.step(_hold_pose(go1, 2))
    after = sim.state()
    t = 3 * go1.control_dt_s
    np.testing.assert_allclose(ref.momentum(after, 1) - before[1], [0.0, 0.0, -go1.mass_kg * G * t], atol=1e-5)
    pushed = ref.momentum(after, 0) - before[0] - (ref.momentum(after, 1) - before[1])
    np.testing.assert_allclose(pushed, force[0, go1.link_names.index("FR_hip")] * 2 * go1.control_dt_s, rtol=1e-3)


def test_copies_stand_apart_in_the_shared_world_and_the_state_does_not_show_it():
    """Bullet pairs every overlapping AABB before its collision filter, so copies sharing a spot made a
    step O(N^2); spaced on a grid, the canonical states of identical environments stay identical."""
    from pipeline.sim.pybullet_backend import ENV_SPACING_M
    from pipeline.sim.standing import stand_start, stand_targets

    go1 = robots.load("go1")
    sim = make_simulator("pybullet", go1, 4)
    sim.reset(stand_start(go1, 4))
    for _ in range(20):
        sim.step(np.tile(stand_targets(go1), (4, 1)))
    raw = np.array([sim.client.getBasePositionAndOrientation(b)[0] for b in sim.bodies])
    gaps = np.linalg.norm(raw[:, None, :2] - raw[None, :, :2], axis=2) + np.eye(4) * ENV_SPACING_M
    assert gaps.min() >= ENV_SPACING_M * 0.99
    state = sim.state()
    np.testing.assert_allclose(state.base.pos_w, np.tile(state.base.pos_w[0], (4, 1)), atol=1e-9)
    sim.close()
