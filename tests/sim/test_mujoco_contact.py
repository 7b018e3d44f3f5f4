"""The MuJoCo backend's floating base and ground contact, on the Go1 (pipeline/sim/mjcf.py and
pipeline/sim/mujoco_backend.py): base conventions, free fall, standing, friction on a slope, feet-only
contact, pushes, and fixed-base robots left as they were."""

from __future__ import annotations

import mujoco
import numpy as np
import pinocchio as pin
import pytest

import robots
from pipeline.sim import make_simulator
from pipeline.sim.base import BASE_DOFS, BaseState, JointState, UnsupportedParamError, gravity_in_plane
from pipeline.sim.mjcf import FREE_JOINT, GROUND, foot_geom
from pipeline.sim.standing import stand_start, stand_targets
from pipeline.sim.terrain import TileGround
from randomization import ParamBatch
from tests.support import state_of

G = 9.81


@pytest.fixture(scope="module")
def go1() -> robots.Robot:
    return robots.load("go1")


def _airborne(robot: robots.Robot, n: int, seed: int = 0) -> JointState:
    """Tilted, moving, spinning bases 1 m up, joints near the stand pose and moving."""
    rng = np.random.default_rng(seed)
    pos = np.array(robot.default_pose) + rng.uniform(-0.1, 0.1, size=(n, robot.n_joints))
    return state_of(robot, pos, rng.uniform(-1.0, 1.0, size=(n, robot.n_joints)), rng)


def _hold(robot: robots.Robot, state: JointState) -> np.ndarray:
    """PD targets at the current joint positions: zero torque at rest."""
    return state.joint_pos[:, robot.actuated_index]


def _quat_matrix(quat_wxyz: np.ndarray) -> np.ndarray:
    return pin.Quaternion(quat_wxyz[0], *quat_wxyz[1:]).toRotationMatrix()


def _frictionless(robot: robots.Robot, n: int) -> ParamBatch:
    """No joint damping or friction: rigid-body dynamics alone, which Pinocchio's aba computes."""
    params = ParamBatch.nominal(robot, n)
    params.joint_damping_delta[:] = -np.array([j.damping for j in robot.joints])
    params.joint_friction_delta[:] = -np.array([j.friction for j in robot.joints])
    return params


# --- the base: conventions


def test_base_state_round_trips_and_means_what_base_state_says(go1):
    """reset then state returns the base (and joints) as given; and MuJoCo reads it as BaseState
    defines it: the trunk frame's origin and wxyz orientation (xpos, xquat), its origin's world-frame
    linear velocity and its body-frame angular velocity (mj_objectVelocity of the trunk frame).
    Catches a base left out, a quaternion in xyzw, or velocities in the other frames."""
    n = 3
    sim = make_simulator("mujoco", go1, n)
    start = _airborne(go1, n, seed=1)
    sim.reset(start)
    state = sim.state()
    for field in ("pos_w", "quat_wxyz", "lin_vel_w", "ang_vel_b"):
        np.testing.assert_array_equal(getattr(state.base, field), getattr(start.base, field), err_msg=field)
    np.testing.assert_array_equal(state.joint_pos, start.joint_pos)
    np.testing.assert_array_equal(state.joint_vel, start.joint_vel)
    trunk = sim.model.body(go1.base_link).id
    for i in range(n):
        model, data = sim.engine_model(i), sim.batch.get_data(i)
        mujoco.mj_forward(model, data)
        np.testing.assert_allclose(data.xpos[trunk], start.base.pos_w[i], atol=1e-12)
        np.testing.assert_allclose(data.xquat[trunk], start.base.quat_wxyz[i], atol=1e-12)
        world, local = np.zeros(6), np.zeros(6)  # [angular, linear] at the trunk frame's origin
        mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_XBODY, trunk, world, 0)
        mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_XBODY, trunk, local, 1)
        np.testing.assert_allclose(world[3:], start.base.lin_vel_w[i], atol=1e-12)
        np.testing.assert_allclose(local[:3], start.base.ang_vel_b[i], atol=1e-12)
    # A subset reset moves only its environments, base included.
    other = _airborne(go1, 1, seed=2)
    sim.reset(other, env_ids=[2])
    after = sim.state()
    np.testing.assert_array_equal(after.base.pos_w[2], other.base.pos_w[0])
    np.testing.assert_array_equal(after.base.quat_wxyz[:2], start.base.quat_wxyz[:2])


def test_forward_dynamics_of_the_floating_base_matches_pinocchio(go1):
    """(N, 6 + J) accelerations: d/dt lin_vel_w (world), d/dt ang_vel_b (body), then the joints, equal
    Pinocchio's free-flyer aba at random tilted, spinning states converted to its conventions (xyzw,
    body-frame linear velocity, spatial acceleration: the origin's classical acceleration is
    R (a_lin + w x v_b)). The bases sit 0.1 m up, feet deep in the ground: contacts must be bypassed.
    Catches a base convention mix-up (classical vs spatial, world vs body axes) or contact forces in
    forward dynamics."""
    n = 4
    sim = make_simulator("mujoco", go1, n)
    sim.set_params(_frictionless(go1, n))
    state = _airborne(go1, n, seed=3)
    state = JointState(
        state.joint_pos,
        state.joint_vel,
        BaseState(state.base.pos_w * [1, 1, 0.1], state.base.quat_wxyz, state.base.lin_vel_w, state.base.ang_vel_b),
    )
    torque = np.random.default_rng(4).uniform(-5.0, 5.0, size=(n, go1.n_joints))
    acc = sim.forward_dynamics(state, torque)
    assert acc.shape == (n, BASE_DOFS + go1.n_joints)

    model = pin.buildModelFromXML(go1.urdf.physics_urdf, pin.JointModelFreeFlyer())
    data = model.createData()
    q_idx = [model.idx_qs[model.getJointId(name)] for name in go1.joint_names]
    v_idx = [model.idx_vs[model.getJointId(name)] for name in go1.joint_names]
    for i in range(n):
        b = state.base
        rot = _quat_matrix(b.quat_wxyz[i])
        q, v, tau = np.zeros(model.nq), np.zeros(model.nv), np.zeros(model.nv)
        q[:3], q[3:6], q[6] = b.pos_w[i], b.quat_wxyz[i, 1:], b.quat_wxyz[i, 0]
        q[q_idx] = state.joint_pos[i]
        v_body = rot.T @ b.lin_vel_w[i]
        v[:3], v[3:6] = v_body, b.ang_vel_b[i]
        v[v_idx] = state.joint_vel[i]
        tau[v_idx] = torque[i]
        a = pin.aba(model, data, q, v, tau)
        lin = rot @ (a[:3] + np.cross(b.ang_vel_b[i], v_body))
        np.testing.assert_allclose(acc[i, :3], lin, rtol=1e-7, atol=1e-7)
        np.testing.assert_allclose(acc[i, 3:6], a[3:6], rtol=1e-7, atol=1e-7)
        np.testing.assert_allclose(acc[i, BASE_DOFS:], a[v_idx], rtol=1e-7, atol=1e-6)


def test_forward_dynamics_at_rest_is_gravity_on_a_tilted_ground(go1):
    """A robot at rest under no torque falls as a whole: base acceleration = the environment's
    gravity (tilted by set_ground_slope), nothing else accelerates."""
    slopes = np.array([0.0, 0.3, -0.5])
    sim = make_simulator("mujoco", go1, 3)
    sim.set_ground_slope(slopes)
    rest = state_of(go1, np.tile(go1.default_pose, (3, 1)), np.zeros((3, go1.n_joints)))
    acc = sim.forward_dynamics(rest, np.zeros((3, go1.n_joints)))
    np.testing.assert_allclose(acc[:, :3], gravity_in_plane(slopes), atol=1e-9)
    np.testing.assert_allclose(acc[:, 3:], 0.0, atol=1e-9)


# --- contact


def test_free_fall_accelerates_the_base_at_g_with_no_contact(go1):
    """Airborne, at rest, joints held where they are (zero PD torque): for 0.2 s the base velocity is
    gravity x t and its height follows semi-implicit Euler's z0 - g h^2 k (k + 1) / 2 exactly, joints do not
    move, and no foot reports a force. Per-environment slopes tilt the fall."""
    slopes = np.array([0.0, 0.4])
    sim = make_simulator("mujoco", go1, 2)
    sim.set_ground_slope(slopes)
    start = state_of(go1, np.tile(go1.default_pose, (2, 1)), np.zeros((2, go1.n_joints)))
    sim.reset(start)
    steps = 10
    for _ in range(steps):
        sim.step(_hold(go1, start))
        contacts = sim.foot_contacts()
        assert contacts.normal_force_n.shape == (2, len(go1.feet))
        assert not contacts.in_contact.any() and np.all(contacts.normal_force_n == 0.0)
    k, h = steps * go1.decimation, go1.timestep_s
    state = sim.state()
    gravity = gravity_in_plane(slopes)
    np.testing.assert_allclose(state.base.lin_vel_w, gravity * k * h, atol=1e-9)
    np.testing.assert_allclose(state.base.pos_w - start.base.pos_w, gravity * h**2 * k * (k + 1) / 2, atol=1e-9)
    np.testing.assert_allclose(state.base.ang_vel_b, 0.0, atol=1e-9)
    np.testing.assert_allclose(state.joint_pos, start.joint_pos, atol=1e-7)  # round-off: ~2e-9 rad


def test_standing_the_feet_carry_the_weight(go1):
    """The Go1 set on its feet in the stand pose (lowest foot sphere touching the plane), held by PD
    with the gravity feedforward folded into its targets: after 2 s the feet's normal forces add up to
    m g within 1 %, every foot is in contact, the base drifted at most 1 cm horizontally and stands
    within 1 cm of its start height. Catches contacts off, forces of the wrong sign or frame, feet
    missing from the report, or a robot that slides or sinks."""
    n = 2
    sim = make_simulator("mujoco", go1, n)
    start = stand_start(go1, n)
    sim.reset(start)
    assert not sim.foot_contacts().in_contact.any()  # no physics step yet: nothing to report
    targets = np.tile(stand_targets(go1), (n, 1))
    for _ in range(round(2.0 / go1.control_dt_s)):
        sim.step(targets)
    contacts, state = sim.foot_contacts(), sim.state()
    weight = go1.mass_kg * G
    np.testing.assert_allclose(contacts.normal_force_n.sum(axis=1), weight, rtol=0.01)
    assert contacts.in_contact.all() and np.all(contacts.normal_force_n > 0.1 * weight / len(go1.feet))
    drift = np.linalg.norm(state.base.pos_w[:, :2] - start.base.pos_w[:, :2], axis=1)
    assert np.all(drift <= 0.01), drift
    np.testing.assert_allclose(state.base.pos_w[:, 2], start.base.pos_w[:, 2], atol=0.01)
    np.testing.assert_allclose(state.base.quat_wxyz[:, 0], 1.0, atol=1e-3)
    sim.reset(start.take(np.array([0])), env_ids=[1])
    assert sim.foot_contacts().in_contact.tolist() == [[True] * 4, [False] * 4]


def test_foot_friction_scale_sets_each_contacts_coefficient_exactly(go1):
    """foot_friction_scale per foot and environment becomes the foot-ground contact's mu exactly
    (no max-combination with the plane's friction): read from MuJoCo's own contacts."""
    n = 2
    sim = make_simulator("mujoco", go1, n)
    params = ParamBatch.nominal(go1, n)
    params.foot_friction_scale[1] = [0.3, 0.6, 0.9, 1.2]
    sim.set_params(params)
    sim.reset(stand_start(go1, n, height_offset_m=-0.002))  # every foot 2 mm deep: four contacts
    expected = params.foot_friction(go1)
    for i in range(n):
        model, data = sim.engine_model(i), sim.batch.get_data(i)
        mujoco.mj_forward(model, data)
        assert data.ncon == len(go1.feet)
        by_foot = {}
        for c in range(data.ncon):
            geoms = {model.geom(data.contact.geom1[c]).name, model.geom(data.contact.geom2[c]).name}
            assert GROUND in geoms
            (foot,) = geoms - {GROUND}
            by_foot[foot] = data.contact.friction[c][:2]
        for k, f in enumerate(go1.feet):
            np.testing.assert_array_equal(by_foot[foot_geom(f.link)], [expected[i, k]] * 2)


def test_a_robot_slides_above_the_friction_angle_and_holds_below_it(go1):
    """Per-environment mu (foot_friction_scale) and slope (set_ground_slope), the Go1 standing under PD
    targets for its slope: below atan(mu) it holds (under 2 mm in the second second; MuJoCo's soft
    friction creeps, see mjcf.py), above it it slides down with Coulomb's g (sin a - mu cos a) within
    15 %. Envs 1 and 2 share the slope and differ in mu only: mu must be the environment's own.
    Catches per-environment friction that does not reach MuJoCo (env 1 would hold at the nominal
    mu 1) or mu combined with the plane's by max (1: env 1 would hold). Slopes stay under 0.45 rad:
    at 0.55 rad the PD-held Go1 tips over its downhill feet before it can show its friction."""
    mu = np.array([0.35, 0.35, 0.6])
    slopes = np.array([0.8 * np.arctan(0.35), 0.40, 0.40])
    n = len(mu)
    sim = make_simulator("mujoco", go1, n)
    params = ParamBatch.nominal(go1, n)
    params.foot_friction_scale[:] = (mu / go1.ground_friction)[:, None]
    sim.set_params(params)
    sim.set_ground_slope(slopes)
    sim.reset(stand_start(go1, n))
    targets = np.array([stand_targets(go1, slope) for slope in slopes])
    steps = round(1.0 / go1.control_dt_s)
    for _ in range(steps):
        sim.step(targets)
    one = sim.state()
    for _ in range(steps):
        sim.step(targets)
    two = sim.state()
    moved = two.base.pos_w[:, 0] - one.base.pos_w[:, 0]
    holds = np.tan(slopes) < mu
    assert np.all(np.abs(moved[holds]) < 0.002), moved
    accel = (two.base.lin_vel_w[:, 0] - one.base.lin_vel_w[:, 0]) / 1.0
    coulomb = G * (np.sin(slopes) - mu * np.cos(slopes))
    np.testing.assert_allclose(accel[~holds], coulomb[~holds], rtol=0.15)
    assert np.all(two.base.pos_w[~holds, 0] > 0.5)  # downhill is +x
    assert sim.foot_contacts().in_contact[holds].all()


def test_only_the_feet_touch_the_ground(go1):
    """The Go1 dropped upside down (feet up) just above the plane: its trunk, hips and thighs fall
    through the ground in free fall, nothing but a foot can touch the plane. And the model holds no
    other contact: every geom is out of dynamic collision, one explicit pair per foot with the plane."""
    sim = make_simulator("mujoco", go1, 1)
    upside_down = np.array([[0.0, 1.0, 0.0, 0.0]])  # pi about x
    start = JointState(
        np.array([go1.default_pose]),
        np.zeros((1, go1.n_joints)),
        BaseState(np.array([[0.0, 0.0, 0.1]]), upside_down, np.zeros((1, 3)), np.zeros((1, 3))),
    )
    sim.reset(start)
    steps = 12  # 0.24 s, a 0.28 m fall: the trunk (its box +-0.06 m) is below z = 0, the feet still above
    for _ in range(steps):
        sim.step(_hold(go1, start))
        assert not sim.foot_contacts().in_contact.any()
    k, h = steps * go1.decimation, go1.timestep_s
    z = sim.state().base.pos_w[0, 2]
    assert z == pytest.approx(0.1 - G * h**2 * k * (k + 1) / 2, abs=1e-9)
    assert z < -0.1
    m = sim.model
    assert np.all(m.geom_contype == 0) and np.all(m.geom_conaffinity == 0)
    pairs = {frozenset((m.geom(m.pair_geom1[p]).name, m.geom(m.pair_geom2[p]).name)) for p in range(m.npair)}
    assert pairs == {frozenset((foot_geom(f.link), GROUND)) for f in go1.feet}
    assert np.all(m.pair_dim == 3)
    assert sim.tiles is None and m.ngeom == 1 + len(go1.feet)  # the plane and the feet: no tiles unless asked


def test_a_push_on_a_link_changes_the_momentum_by_its_impulse(go1):
    """apply_link_forces on the floating Go1 (airborne): the whole robot's linear momentum changes by
    gravity's and the push's impulse, (m g + F) t, to the discretisation's 1 %."""
    sim = make_simulator("mujoco", go1, 1)
    start = state_of(go1, np.array([go1.default_pose]), np.zeros((1, go1.n_joints)))
    sim.reset(start)
    push = np.zeros((1, len(go1.link_names), 3))
    push[0, go1.link_names.index("FR_thigh")] = [40.0, -20.0, 0.0]
    sim.apply_link_forces(push)
    sim.step(_hold(go1, start))
    model, data = sim.engine_model(0), sim.batch.get_data(0)
    mujoco.mj_forward(model, data)
    mujoco.mj_subtreeVel(model, data)
    trunk = model.body(go1.base_link).id
    momentum = model.body_subtreemass[trunk] * data.subtree_linvel[trunk]
    t = go1.control_dt_s
    np.testing.assert_allclose(momentum, (go1.mass_kg * np.array([0.0, 0.0, -G]) + push[0].sum(axis=0)) * t, rtol=0.01)


# --- fixed-base robots: untouched


@pytest.mark.parametrize("name", ["cartpole", "acrobot", "panda"])
def test_fixed_base_robots_keep_contacts_off_and_have_no_feet(name):
    robot = robots.load(name)
    sim = make_simulator("mujoco", robot, 2)
    m = sim.model
    assert m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
    assert m.npair == 0 and FREE_JOINT not in [m.joint(j).name for j in range(m.njnt)]
    assert m.nq == robot.n_joints
    contacts = sim.foot_contacts()
    assert contacts.normal_force_n.shape == (2, 0) and contacts.in_contact.dtype == bool
    assert sim.state().base is None
    with pytest.raises(UnsupportedParamError, match="no ground"):
        sim.set_ground_slope(np.zeros(2))
    with pytest.raises(UnsupportedParamError, match="no ground"):
        sim.set_uneven_ground(TileGround(0.25, 0.01))
    assert sim.model.ngeom == make_simulator("mujoco", robot, 1).model.ngeom  # nothing was added
