"""Uneven ground in the MuJoCo backend (``MujocoSimulator.set_uneven_ground``, ``mjcf.TileField``): tile
boxes whose tops are ``TileGround``'s heights for each environment's own index, feet-only contacts with
exactly mu per foot, foot forces, the plane restored, and the rebuild keeping parameters and slopes."""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pytest

import robots
from pipeline.sim import make_simulator
from pipeline.sim.base import BaseState, JointState, UnsupportedParamError
from pipeline.sim.mjcf import (
    GROUND,
    PLANE_DROP_M,
    TILE_FIELD_HALF_M,
    TileField,
    build_model,
    foot_geom,
    tile_geom,
)
from pipeline.sim.standing import foot_points_w, stand_start, stand_targets
from pipeline.sim.terrain import TileGround
from randomization import ParamBatch
from randomization.profiles import GROUND_TILE_M, PROFILES

G = 9.81
STAND_S = 2.0
ROUGH = TileGround(0.25, 0.02, seed=7)
"""2 cm tiles of 0.25 m, as in the proxy's severe profile (randomization.profiles; another seed)."""


@pytest.fixture(scope="module")
def go1() -> robots.Robot:
    return robots.load("go1")


def _stand(robot: robots.Robot, n: int, ground: TileGround | None, seconds: float = STAND_S):
    """n Go1s in the stand pose held by PD with the gravity feedforward, for ``seconds``, on ``ground``
    (None: the plane). On tiles each starts with its highest foot on its tile, the others above theirs."""
    sim = make_simulator("mujoco", robot, n)
    start = stand_start(robot, n)
    if ground is not None:
        sim.set_uneven_ground(ground)
        feet = foot_points_w(robot, start)
        start.base.pos_w[:, 2] += ground(feet[:, :, :2], np.arange(n)).max(axis=1)
    sim.reset(start)
    targets = np.tile(stand_targets(robot), (n, 1))
    for _ in range(round(seconds / robot.control_dt_s)):
        sim.step(targets)
    return sim


def _plane_at(points: np.ndarray, values: np.ndarray, where: np.ndarray) -> np.ndarray:
    """(n,) the least-squares plane through (n, F) ``values`` at (n, F, 2) ``points``, evaluated at (n, 2)."""
    out = np.empty(len(values))
    for i in range(len(values)):
        design = np.column_stack([np.ones(points.shape[1]), points[i]])
        coef = np.linalg.lstsq(design, values[i], rcond=None)[0]
        out[i] = coef @ np.r_[1.0, where[i]]
    return out


# --- the field


def test_the_field_covers_its_square_with_tiles_as_terrain_indexes_them(go1):
    """256 boxes of 0.25 m cover +-2 m, tile (i, j) centred at ((i + 1/2) t, (j + 1/2) t); in every
    environment each box's top is TileGround's height for that environment's index at that tile (the
    environments differ), the boxes reach below the plane, which lies 1 cm below the lowest possible tile."""
    n = 3
    sim = make_simulator("mujoco", go1, n)
    sim.set_uneven_ground(ROUGH)
    field = sim.tiles
    assert len(field.index) == 256
    np.testing.assert_array_equal(field.index.min(axis=0), [-8, -8])
    np.testing.assert_array_equal(field.index.max(axis=0), [7, 7])
    assert np.all(np.abs(field.centres_m) < TILE_FIELD_HALF_M)
    ids = [sim.model.geom(tile_geom(int(i), int(j))).id for i, j in field.index]
    size = sim.model.geom_size[ids]
    np.testing.assert_array_equal(size[:, :2], ROUGH.tile_m / 2)
    plane_z = sim.model.geom_pos[sim.model.geom(GROUND).id, 2]
    assert plane_z == pytest.approx(-ROUGH.amplitude_m - PLANE_DROP_M)
    tops = []
    for env in range(n):
        model = sim.engine_model(env)
        pos = model.geom_pos[ids]
        np.testing.assert_array_equal(pos[:, :2], field.centres_m)
        top = pos[:, 2] + size[:, 2]
        # TileGround at points inside each tile, not only its centre: the box is that tile.
        inside = field.centres_m + np.array([0.4, -0.3]) * ROUGH.tile_m
        np.testing.assert_allclose(top, ROUGH(inside[None], np.array([env]))[0], atol=1e-15)
        assert np.all(pos[:, 2] - size[:, 2] < plane_z)  # every box reaches below the plane
        tops.append(top)
    assert np.all(np.abs(np.array(tops)) <= ROUGH.amplitude_m)
    assert np.abs(tops[0] - tops[1]).mean() > 0.005  # a terrain of its own per environment


def _world_bvh_aabb(model: mujoco.MjModel, geom_pos: np.ndarray) -> np.ndarray:
    """(B, 6) the world body's bounding-volume hierarchy (centre, half-size) for geom positions (ngeom, 3),
    as MuJoCo's compiler builds it: a leaf is its geom's box (geom_aabb about geom_pos, geom_quat), every
    other node the union of its children (which follow it). The tree's shape depends on the xy layout only."""
    adr, num = int(model.body_bvhadr[0]), int(model.body_bvhnum[0])
    lo, hi = np.empty((num, 3)), np.empty((num, 3))
    for node in range(num - 1, -1, -1):
        kids = [int(c) for c in model.bvh_child[adr + node] if c >= 0]
        if kids:
            lo[node], hi[node] = lo[kids].min(axis=0), hi[kids].max(axis=0)
            continue
        g = int(model.bvh_nodeid[adr + node])
        rot = np.empty(9)
        mujoco.mju_quat2Mat(rot, model.geom_quat[g])
        rot = rot.reshape(3, 3)
        centre, half = geom_pos[g] + rot @ model.geom_aabb[g, :3], np.abs(rot) @ model.geom_aabb[g, 3:]
        lo[node], hi[node] = centre - half, centre + half
    return np.concatenate([(lo + hi) / 2, (hi - lo) / 2], axis=1)


def test_the_world_bounding_volumes_follow_the_tiles(go1):
    """MuJoCo's midphase prunes with the world body's bounding volumes, compiled at the tiles' compiled
    positions: every environment's model carries those of its own moved tiles (mj_setConst rebuilds them
    from geom_pos, as the compiler does: checked against the construction, which reproduces the compiled
    boxes exactly), and the root's top is the highest tile's."""
    model = build_model(go1, TileField(ROUGH))
    adr, num = model.body_bvhadr[0], model.body_bvhnum[0]
    assert num == 2 * 256 - 1
    np.testing.assert_array_equal(_world_bvh_aabb(model, model.geom_pos), model.bvh_aabb[adr : adr + num])
    sim = make_simulator("mujoco", go1, 2)
    sim.set_uneven_ground(ROUGH)
    for env in range(2):
        m = sim.engine_model(env)
        np.testing.assert_allclose(m.bvh_aabb[adr : adr + num], _world_bvh_aabb(m, m.geom_pos), rtol=0, atol=1e-15)
        root = m.bvh_aabb[adr]
        assert root[2] + root[5] == pytest.approx(max(ROUGH(sim.tiles.centres_m[None], np.array([env]))[0]))


def test_a_field_of_too_many_tiles_is_refused():
    with pytest.raises(ValueError, match="MAX_TILES"):
        TileField(TileGround(0.02, 0.01))


# --- standing


def test_at_amplitude_zero_the_tiles_are_the_plane(go1):
    """Flat tiles (amplitude 0, tops at z = 0): the Go1 stands exactly as on the plane -- the feet sit
    inside tiles, and a sphere on a box's top makes the sphere-plane contact (depth, point, frame), so the
    states agree to round-off (measured 2e-13) and so do the foot forces."""
    n = 2
    flat, tiles = _stand(go1, n, None), _stand(go1, n, TileGround(0.25, 0.0))
    a, b = flat.state(), tiles.state()
    np.testing.assert_allclose(b.base.pos_w, a.base.pos_w, atol=1e-10)
    np.testing.assert_allclose(b.base.quat_wxyz, a.base.quat_wxyz, atol=1e-10)
    np.testing.assert_allclose(b.joint_pos, a.joint_pos, atol=1e-10)
    np.testing.assert_allclose(tiles.foot_contacts().normal_force_n, flat.foot_contacts().normal_force_n, rtol=1e-8)


def test_each_environment_stands_on_its_own_tiles(go1):
    """2 cm tiles, six environments standing for 2 s. Per foot: its contact point (the sphere's lowest
    point) is at the height TileGround gives for that environment under that foot's centre, less the soft
    contact's sink, which MuJoCo makes proportional to the foot's load: the sink per newton measured on the
    plane (0.089 mm/N, 2.3-3.4 mm for the Go1's loads there) predicts it within 0.25 mm (a light foot, under
    its solimp width of 1 mm, sinks a little more per newton). The base stands as much above or below its
    flat-ground height as the plane through its feet's tile heights at its xy, within 4 mm (the stance
    is PD-compliant). The feet carry m g. The check fails with another environment's terrain."""
    n = 8
    plane, sim = _stand(go1, 1, None), _stand(go1, n, ROUGH)
    plane_feet = foot_points_w(go1, plane.state())[0]
    per_newton = -plane_feet[:, 2] / plane.foot_contacts().normal_force_n[0]
    assert np.all((per_newton > 0.08e-3) & (per_newton < 0.1e-3)), per_newton
    state, contacts = sim.state(), sim.foot_contacts()
    weight = go1.mass_kg * G
    np.testing.assert_allclose(contacts.normal_force_n.sum(axis=1), weight, rtol=0.01)
    assert contacts.in_contact.all()
    feet = foot_points_w(go1, state)
    envs = np.arange(n)
    under = ROUGH(feet[:, :, :2], envs)
    sink = under - feet[:, :, 2]
    assert np.all((sink > 0.0) & (sink < 0.006)), sink
    predicted = per_newton * contacts.normal_force_n
    np.testing.assert_allclose(sink, predicted, atol=0.25e-3)
    rise = state.base.pos_w[:, 2] - plane.state().base.pos_w[0, 2]
    expected = _plane_at(feet[:, :, :2], under, state.base.pos_w[:, :2])
    np.testing.assert_allclose(rise, expected, atol=0.006)
    assert np.sqrt(np.mean((rise - expected) ** 2)) < 0.0025
    assert np.ptp(expected) > 0.015  # the terrains move the bases by more than the tolerance
    # Each environment's own terrain, not another's: with the neighbour's index neither feet nor bases fit.
    neighbour = ROUGH(feet[:, :, :2], (envs + 1) % n)
    assert np.mean(np.abs(neighbour - feet[:, :, 2] - predicted) < 0.25e-3) < 0.2
    wrong = _plane_at(feet[:, :, :2], neighbour, state.base.pos_w[:, :2])
    assert np.sqrt(np.mean((rise - wrong) ** 2)) > 0.005
    assert np.abs(under[0] - under[1]).max() > 0.005  # two environments, two terrains


def test_beyond_the_field_the_robot_stands_on_the_plane_below_it(go1):
    """A Go1 standing 3 m out (off the +-2 m field) stands on the plane, 1 cm below the lowest tile a
    2 cm ground can draw: its base exactly that much lower than on the flat ground, its feet reported
    carrying m g (the foot sensors count the plane's contacts too)."""
    n = 2
    plane = _stand(go1, 1, None)
    sim = make_simulator("mujoco", go1, n)
    sim.set_uneven_ground(ROUGH)
    start = stand_start(go1, n, height_offset_m=-ROUGH.amplitude_m - PLANE_DROP_M)
    start.base.pos_w[:, :2] = [[3.0, 0.0], [0.0, -3.0]]
    sim.reset(start)
    targets = np.tile(stand_targets(go1), (n, 1))
    for _ in range(round(STAND_S / go1.control_dt_s)):
        sim.step(targets)
    drop = sim.state().base.pos_w[:, 2] - plane.state().base.pos_w[0, 2]
    np.testing.assert_allclose(drop, -ROUGH.amplitude_m - PLANE_DROP_M, atol=1e-9)
    np.testing.assert_allclose(
        sim.foot_contacts().normal_force_n, plane.foot_contacts().normal_force_n[[0, 0]], rtol=1e-6
    )


def test_mujoco_and_the_proxy_stand_on_the_same_terrain(go1):
    """The proxy's uneven ground (a profile's ground_step_height_m: TileGround(GROUND_TILE_M, h), seed 0)
    and MuJoCo's tiles of the same TileGround, environment by environment: the proxy holds every foot on
    its tile (rigid contact), and MuJoCo's bases stand lower by its soft sink alone (measured -1.9 to -3.0 mm,
    -6.0 mm in an environment whose landing slid 7 cm), while the terrain moves the bases by 20 mm."""
    n = 8
    nominal = PROFILES["nominal"]
    rough = dataclasses.replace(nominal, proxy=dataclasses.replace(nominal.proxy, ground_step_height_m=0.02))
    ground = TileGround(GROUND_TILE_M, 0.02)
    mujoco_sim = _stand(go1, n, ground)
    proxy = make_simulator("proxy", go1, n, rough)
    start = stand_start(go1, n)
    start.base.pos_w[:, 2] += ground(foot_points_w(go1, start)[:, :, :2], np.arange(n)).max(axis=1)
    proxy.reset(start)
    targets = np.tile(stand_targets(go1), (n, 1))
    for _ in range(round(STAND_S / go1.control_dt_s)):
        proxy.step(targets)
    feet = foot_points_w(go1, proxy.state())
    np.testing.assert_allclose(feet[:, :, 2], ground(feet[:, :, :2], np.arange(n)), atol=1e-4)
    ours, theirs = mujoco_sim.state().base.pos_w[:, 2], proxy.state().base.pos_w[:, 2]
    assert np.ptp(theirs) > 0.015
    sink = np.median(ours - theirs)
    assert -0.004 < sink < -0.001, sink
    np.testing.assert_allclose(ours - theirs, sink, atol=0.0045)


def test_only_the_feet_touch_the_tiles(go1):
    """On tiles, the Go1 dropped upside down just above them falls through in free fall (no trunk, hip or
    thigh contact); the contact filter lets only the foot spheres (contype) meet the tiles (conaffinity),
    and with the robot high above there is no contact at all (no tile-tile pairs)."""
    sim = make_simulator("mujoco", go1, 1)
    sim.set_uneven_ground(ROUGH)
    m = sim.model
    feet = {m.geom(foot_geom(f.link)).id for f in go1.feet}
    tiles = {m.geom(tile_geom(int(i), int(j))).id for i, j in sim.tiles.index}
    assert set(np.flatnonzero(m.geom_contype)) == feet
    assert set(np.flatnonzero(m.geom_conaffinity)) == tiles
    assert np.all(m.geom_contype[list(tiles)] == 0) and np.all(m.geom_conaffinity[list(feet)] == 0)
    start = JointState(
        np.array([go1.default_pose]),
        np.zeros((1, go1.n_joints)),
        BaseState(np.array([[0.0, 0.0, 0.12]]), np.array([[0.0, 1.0, 0.0, 0.0]]), np.zeros((1, 3)), np.zeros((1, 3))),
    )
    sim.reset(start)
    hold = start.joint_pos[:, go1.actuated_index]
    steps = 12
    for _ in range(steps):
        sim.step(hold)
        assert not sim.foot_contacts().in_contact.any()
    k, h = steps * go1.decimation, go1.timestep_s
    assert sim.state().base.pos_w[0, 2] == pytest.approx(0.12 - G * h**2 * k * (k + 1) / 2, abs=1e-9)
    sim.reset(stand_start(go1, 1, height_offset_m=1.0))
    model, data = sim.engine_model(0), sim.batch.get_data(0)
    mujoco.mj_forward(model, data)
    assert data.ncon == 0


def test_foot_friction_scale_sets_each_tile_contacts_mu_exactly(go1):
    """Per-foot, per-environment mu (foot_friction_scale, set before the tiles in env 1 and after them in
    env 2) is every foot-tile contact's coefficient exactly, on both tangents, condim 3: read from MuJoCo's
    own contacts, one per foot (each sits inside a tile)."""
    n = 3
    sim = make_simulator("mujoco", go1, n)
    params = ParamBatch.nominal(go1, n)
    params.foot_friction_scale[1] = [0.3, 0.6, 0.9, 1.2]
    sim.set_params(params)
    sim.set_uneven_ground(ROUGH)
    later = ParamBatch.nominal(go1, 1)
    later.foot_friction_scale[0] = [0.45, 0.5, 0.55, 0.7]
    sim.set_params(later, env_ids=[2])
    start = stand_start(go1, n)
    feet = foot_points_w(go1, start)
    start.base.pos_w[:, 2] += ROUGH(feet[:, :, :2], np.arange(n)).min(axis=1) - 0.002  # every foot in its tile
    sim.reset(start)
    expected = sim.params.foot_friction(go1)
    np.testing.assert_allclose(expected[1:], [[0.3, 0.6, 0.9, 1.2], [0.45, 0.5, 0.55, 0.7]])  # ground_friction 1
    m = sim.model
    tiles = {m.geom(tile_geom(int(i), int(j))).id for i, j in sim.tiles.index}
    for env in range(n):
        model, data = sim.engine_model(env), sim.batch.get_data(env)
        mujoco.mj_forward(model, data)
        assert data.ncon == len(go1.feet)
        by_foot = {}
        for c in range(data.ncon):
            g1, g2 = int(data.contact.geom1[c]), int(data.contact.geom2[c])
            (tile,) = {g1, g2} & tiles
            (foot,) = {g1, g2} - {tile}
            assert data.contact.dim[c] == 3
            by_foot[model.geom(foot).name] = data.contact.friction[c][:2]
        for k, f in enumerate(go1.feet):
            np.testing.assert_array_equal(by_foot[foot_geom(f.link)], [expected[env, k]] * 2)


# --- the rebuild


def test_the_plane_comes_back_with_none(go1):
    """set_uneven_ground(None) after tiles: the model is the flat one again (the same geoms, no tiles,
    the plane at z = 0) and the Go1 stands on it exactly as in a simulator that never had tiles."""
    n = 2
    never = _stand(go1, n, None, seconds=1.0)
    sim = make_simulator("mujoco", go1, n)
    sim.set_uneven_ground(ROUGH)
    sim.set_uneven_ground(None)
    assert sim.tiles is None and sim.model.ngeom == never.model.ngeom
    assert sim.model.geom_pos[sim.model.geom(GROUND).id, 2] == 0.0
    sim.reset(stand_start(go1, n))
    targets = np.tile(stand_targets(go1), (n, 1))
    for _ in range(round(1.0 / go1.control_dt_s)):
        sim.step(targets)
    np.testing.assert_array_equal(sim.state().base.pos_w, never.state().base.pos_w)
    np.testing.assert_array_equal(sim.state().joint_pos, never.state().joint_pos)
    np.testing.assert_array_equal(sim.foot_contacts().normal_force_n, never.foot_contacts().normal_force_n)


def test_parameters_slopes_and_state_survive_the_rebuild(go1):
    """Parameters set before set_uneven_ground (masses, damping, gains, foot friction) and slopes set
    before it are those of the rebuilt world, env by env, as in a flat simulator given the same; the joint
    and base state is carried over, and no foot force is reported before the next step."""
    n = 2
    params = ParamBatch.nominal(go1, n)
    params.link_mass_scale[1] = 1.2
    params.joint_damping_delta[0] = 0.05
    params.pd_gain_scale[1] = 0.8
    params.foot_friction_scale[0] = 0.5
    slopes = np.array([0.0, 0.2])
    flat = make_simulator("mujoco", go1, n)
    tiled = make_simulator("mujoco", go1, n)
    for sim in (flat, tiled):
        sim.set_params(params)
        sim.set_ground_slope(slopes)
    start = stand_start(go1, n, height_offset_m=0.3)
    tiled.reset(start)
    tiled.step(np.tile(stand_targets(go1), (n, 1)))
    moved = tiled.state()
    tiled.set_uneven_ground(ROUGH)
    after = tiled.state()
    np.testing.assert_array_equal(after.base.pos_w, moved.base.pos_w)
    np.testing.assert_array_equal(after.joint_vel, moved.joint_vel)
    assert not tiled.foot_contacts().in_contact.any()
    feet = [tiled.model.geom(foot_geom(f.link)).id for f in go1.feet]  # world geoms (tiles) come first
    for env in range(n):
        a, b = flat.engine_model(env), tiled.engine_model(env)
        for field in ("body_mass", "body_inertia", "dof_damping", "actuator_gainprm", "actuator_biasprm"):
            np.testing.assert_array_equal(getattr(b, field), getattr(a, field), err_msg=field)
        np.testing.assert_array_equal(b.opt.gravity, a.opt.gravity)
        np.testing.assert_array_equal(b.pair_friction, a.pair_friction)
        np.testing.assert_array_equal(b.geom_friction[feet, 0], a.pair_friction[:, 0])


def test_fixed_base_robots_refuse_uneven_ground():
    sim = make_simulator("mujoco", robots.load("cartpole"), 1)
    with pytest.raises(UnsupportedParamError, match="no ground"):
        sim.set_uneven_ground(ROUGH)
