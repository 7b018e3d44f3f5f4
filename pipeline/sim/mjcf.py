"""Generate the MuJoCo model from the robot's URDF with MjSpec.

MuJoCo's URDF import brings kinematics, inertia, joint limits, damping (dof_damping) and friction
(dof_frictionloss) but no actuators; we add them, with sensors and options, so that the model
follows the command semantics of ``pipeline.sim.base``.

Joint limits: a URDF revolute or prismatic joint imports as limited (jnt_range from <limit>), and
MuJoCo resolves it as a *soft* constraint with its defaults, left as they are (it is the training
simulator's world): solref (0.02 s, damping ratio 1) and solimp (0.9, 0.95, 0.001 m, 0.5, 2),
margin 0. A joint pressed into its limit settles about (1 - d) / d * a / k past it, d = 0.9-0.95
the impedance and k = 1 / (0.95 * 0.02 s)^2 ~ 2.8e3 s^-2 the stiffness per unit acceleration a it
is pushed with, and an impact at speed v overshoots by roughly v * 0.02 s / e. Measured: 0.057 rad
on the Panda's joint 4 under a saturated 87 N·m PD push, 0.067 m on the cart-pole's slider at 20 N.
PyBullet (ERP-corrected) and the Pinocchio proxy (rigid, inelastic) penetrate less or not at all;
``parity.py``'s limit rollout states the tolerance this needs.

Floating-base robots (``robot.floating_base``; everything below applies to them only, fixed-base
models are built exactly as before, contacts disabled):

- Base: a free joint (``FREE_JOINT``) on the URDF's root body, the base link (``robots.urdf.floating_at``
  roots the physics URDF there). Its qpos/qvel conventions are ``BaseState``'s (verified, see
  ``mujoco_backend``).
- Contacts: a ground plane ``GROUND`` in the world body and the feet's sphere geoms, as the URDF import
  creates them (centre ``Foot.centre_m``, radius ``Foot.radius_m``, checked here). Every geom has
  contype = conaffinity = 0, so MuJoCo's dynamic collision finds nothing (no self-collision, no foot-foot
  or leg-ground contact), and one explicit ``<pair>`` per foot with the plane is the only contact.
  A pair's friction is the contact's own, not the max-combination of two geoms' (nor priority-based):
  pair_friction = [mu, mu, 0, 0, 0] is exactly ``ParamBatch.foot_friction`` per foot and environment
  (``mujoco_backend`` expands it per simulation). condim 3: Coulomb friction only, no torsional or
  rolling friction; margin and gap 0; no restitution in MuJoCo's contact model.
- Softness: MuJoCo's defaults, unchanged -- solref (0.02 s, damping ratio 1; >= 2 timesteps at 4 ms)
  and solimp (0.9, 0.95, 0.001 m, 0.5, 2). Measured: the Go1 standing (dt 4 ms) rests 2.3-2.4 mm (front feet)
  and 3.3-3.4 mm (rear feet, more load) deep in the plane (GUIDE section 7 saw 0.8-1.1 mm in its probe).
- Friction cone: elliptic, not MuJoCo's default pyramidal, for a measured reason: the pyramid of condim
  3 bounds |f_t1| + |f_t2| <= mu f_n, so its friction is mu along the contact frame's tangents and
  mu / sqrt(2) between them. Measured (a 10 kg box on four r = 2 cm spheres, mu 0.5, 1 s on a slope of
  0.40 rad < atan 0.5 = 0.464): it holds (8 mm of settling) when the slope's fall line is along x and
  slides 317 mm along the diagonal; elliptic holds both (6-7 mm), as the one isotropic Coulomb
  coefficient of ``pipeline.sim.base`` means.
- impratio 100 (default 1): MuJoCo's regularised friction lets a loaded contact creep (slow slippage),
  at a rate set by the foot's inverse effective mass -- large for a light leg carrying a heavy body.
  Measured on the Go1 standing under PD (stand targets) with mu 0.5, steady creep speed after settling at
  slopes 0.1 / 0.2 / 0.3 / 0.4 rad: pyramidal 12 / 24 / 56 / 139 mm/s; elliptic impratio 1: 7 / 14 /
  21 / 39 mm/s; elliptic impratio 10: 0.7 / 1.4 / 2.2 / 4.0 mm/s; elliptic impratio 100: 0.07 / 0.15 /
  0.23 / 0.15 mm/s (with impratio 100, after 1 / 2 / 6 / 26 mm of slip while the stance settles in
  the first 0.5 s) -- a robot that should stand walked off at centimetres per second. MuJoCo's
  modelling guide recommends elliptic cones with impratio 10-100 for legged robots (its Go1 in
  mujoco_menagerie uses 100). Above the friction angle sliding is unchanged (mu 0.5, slope 0.55 rad:
  1.99 m in 2 s, rigid Coulomb sliding 1.89 m). impratio leaves the friction coefficient and the
  normal softness alone.
- Solver: MuJoCo's defaults, stated: Newton, at most 100 iterations, tolerance 1e-8, no noslip pass
  (noslip also suppresses creep but is an ad-hoc post-pass that leaves inverse dynamics ill-defined;
  impratio was enough). Measured Newton iterations per step on the Go1: 1.1 mean standing, 5.4 mean and
  13 at most under random PD targets (falls included), far from the limit. Cost: Go1, 64 environments,
  2 cores: about 1.45e5 physics steps/s, elliptic + impratio 100 and pyramidal alike.
- Contact sensors (one per foot, ``foot_sensor``): the force of that foot's contact with the plane in
  the contact frame, normal first (what ``mj_contactForce`` gives), computed inside every ``mj_step`` and
  copied out by ``mujoco.batch`` with the other sensors -- no Python loop over contacts, and exact for
  the one contact a sphere-plane pair makes. The alternatives: ``batch.get_data(i).contact`` holds no
  contacts in a non-persistent batch (its MjData serve many simulations), and re-running mj_forward to
  get them costs a Python loop and gives the forces at the new state, not the last step's; touch
  sensors need a site around each foot and sum every contact inside it.

Uneven ground (``build_spec(robot, tiles)``, ``MujocoSimulator.set_uneven_ground``; floating-base robots
only, the flat model above is untouched without it):

- Geometry: one box geom per tile of ``terrain.TileGround`` (``TileField``), in the world body, covering
  +-``TILE_FIELD_HALF_M`` = 2 m around the origin (16 x 16 = 256 tiles of 0.25 m): tile (i, j) spans
  [i t, (i+1) t) x [j t, (j+1) t) as ``TileGround`` indexes it, and its top face is flat at that tile's
  height h, normal +z, as the proxy's point model has it. The heights differ per environment: MuJoCo
  compiles the boxes with their tops at z = 0 and ``mujoco_backend`` writes each environment's heights
  into ``geom_pos`` (expanded per simulation; an hfield's data cannot be). The world body's
  bounding-volume hierarchy (``bvh_aabb``), with which the midphase prunes, is compiled from the
  compile-time positions; geom_pos is an input of mj_setConst, which recomputes it (mujoco 4.0.1; checked
  against the compiler's construction, tests/sim/test_uneven_ground.py), so the backend runs the batch's
  set_const after writing the heights -- with the compiled boxes, a foot above z = 0 never reaches a raised
  tile and sinks until it overlaps the stale box (the standing test fails so).
  Each box reaches ``TILE_DEPTH_M`` below the plane, so no foot passes through one.
- Why +-2 m: every check that stands a legged robot on the ground (the conformance suite's stand and drop,
  the tests' stands and pushes) keeps its base within centimetres of the origin, and a stance spans
  +-0.25 m; a walking policy at 0.5 m/s stays on the field for about 3.5 s. Cost grows with the tile count
  (kinematics and midphase every step, below), so the field is no larger than that. Beyond it lies the plane,
  ``PLANE_DROP_M`` = 1 cm below the lowest height the ground can draw (z = -amplitude - 1 cm): a robot that
  walks off steps down at most 2 amplitude + 1 cm, onto flat ground, and the box sides at the rim are walls
  up to each tile's top -- there MuJoCo and the proxy (whose tiles never end) no longer stand on the same
  terrain. The plane lies below every tile (not at -amplitude exactly) because a foot touching a tile and
  the plane at once makes two contacts, each soft: a stiffer, split support that flat tiles do not have.
- Contacts, feet only, by contype/conaffinity: tiles conaffinity 1 and contype 0, foot spheres contype 1
  and conaffinity 0, every other geom 0/0: foot-tile contacts only (no tile-tile: same body and neither has
  a contype; no foot-foot; no link-tile). The plane keeps its explicit pairs, unchanged. Friction: the foot
  spheres have geom priority ``FOOT_PRIORITY`` above the tiles', and MuJoCo takes a contact's condim,
  friction and solref/solimp from the higher-priority geom (no max-combination): condim 3, mu =
  geom_friction[0] of the foot on both tangents, which ``mujoco_backend`` sets per foot and environment
  exactly as pair_friction, and MuJoCo's default solref/solimp, the plane pairs' own. The alternative,
  one explicit pair per (foot, tile), is the same physics (measured: bit-identical foot forces) at a cost
  linear in the pairs, every one tested every step. Measured on the standing Go1, 64 environments, raw
  mujoco.batch on one thread, CPU time (a shared 2-core machine; flat 7.7e4 physics steps/s), relative
  to the flat plane: filtering 0.69 with 256 tiles (+-2 m), 0.50 with 1024 (+-4 m), 0.23 with 4096;
  explicit pairs 0.55 with 256 tiles (1024 pairs), 0.26 with 1024 tiles (4096 pairs). The backend's
  ``step`` on tiles: 0.70 x flat (1.04e5 against 1.49e5 physics steps/s on 2 threads, 5.4e4 against
  7.7e4 on one). Per physics step, 256 tiles add about 3 us of kinematics (every tile's pose) and 4 us
  of collision (the world body's midphase tree, sphere-box narrowphase) to the flat model's ~13 us; the
  kinematics grows with the tile count (44 us at 4096), and expanding geom_pos costs nothing measurable
  (the same rate with the heights shared or expanded, at 5 or 50 steps per call).
- Edges: a foot sphere within its radius of a tile edge also meets the neighbouring box -- the side face
  of a higher neighbour (a horizontal normal) or the rim of its own tile when its centre has passed over
  a lower one. The proxy's point model knows neither: it stands every foot on the tile under the sphere's
  centre. On coplanar tiles (amplitude 0) a sphere over an edge makes two contacts with the one surface,
  two soft constraints sharing its load: measured, the Go1's front feet centred on an edge sink 1.17 mm
  instead of the plane's 2.35 mm (their sensors, which sum both, read the same load). The stand start
  puts every foot at least 3 cm from a tile edge (feet at x = 0.220 / -0.156 m, y = +-0.127 m; 0.25 m
  tiles).
- Foot sensors on tiles: each foot's sensor sums all its contacts with the world body (tiles and plane;
  reduce="netforce"), world axes; the normal force reported is the z component, the plane's normal
  (what the interface means; a side-face contact contributes only its friction's vertical part).
- Amplitude 0 is the flat plane: sphere-box contacts on a tile's top have the sphere-plane contact's
  depth, point and frame; measured on the standing Go1, base and joints within 2e-13 of the plane's after
  2 s (round-off).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass

import mujoco
import numpy as np

from pipeline.sim.terrain import TileGround
from robots.model import Robot
from robots.urdf import RobotError

# fusestatic=false keeps every URDF link a body, so per-link parameters reach the link they name
# (MuJoCo's URDF default fuses fixed-jointed links into their parent). inertiafromgeom=false: the
# URDF <inertial> tags are the only source of inertia, as in PyBullet (URDF_USE_INERTIA_FROM_FILE)
# and Pinocchio.
FRICTION_DMAX = 0.9999
_COMPILER = {
    "fusestatic": "false",
    "inertiafromgeom": "false",
    "discardvisual": "true",
    "balanceinertia": "false",
}
FREE_JOINT = "base_free"
"""MuJoCo's free joint on a floating robot's base link."""
GROUND = "ground"
"""The ground plane geom (world body, z = 0, normal +z)."""
IMPRATIO = 100.0
"""Frictional-to-normal impedance ratio of the elliptic cones (see the module docstring)."""
_CONTACT_REDUCE_MAXFORCE = 2
"""mjCONREDUCE maxforce, sensor_intprm[1] of a contact sensor (no Python enum in mujoco 4.0.1)."""
_CONTACT_REDUCE_NETFORCE = 3
"""mjCONREDUCE netforce: the matched contacts' total force, world axes (engine_sensor.c)."""
_WORLD = "world"
TILE_FIELD_HALF_M = 2.0
"""Half-width of the square of tiles around the origin, m (the module docstring says why)."""
PLANE_DROP_M = 0.01
"""With tiles, the plane lies this far below the lowest tile a ground can draw (z = -amplitude - this)."""
TILE_DEPTH_M = 0.1
"""Each tile box reaches at least this far below the plane (its half-height is amplitude + drop/2 +
depth/2): never thin enough for a foot to pass through, and no gap under a tile at the field's rim."""
MAX_TILES = 4096
"""The most tiles a field may hold (a 64 x 64 grid): memory and compile time grow with the count."""
FOOT_PRIORITY = 1
"""Geom priority of the foot spheres on tiles (tiles: 0): their contacts take the foot's friction."""
MIMIC_IMPEDANCE = 0.9999
"""solimp d of the mimic joints' equality constraints: mjMAXIMP, the stiffest MuJoCo allows."""
MIMIC_TIMECONST_STEPS = 2
"""solref time constant of the mimic equalities, in timesteps (refsafe's minimum)."""
MOTOR_DYNPRM_UNSET = 0.0
"""dynprm[0] of a lagged motor as compiled: MuJoCo floors a filter's time constant at mjMINVAL, so 0 is
no lag (the applied torque is the input within round-off) until the backend writes each environment's."""


def build_spec(robot: Robot, tiles: TileField | None = None, motor_dynamics: bool = False) -> mujoco.MjSpec:
    """The robot's model: exactly as before with ``tiles`` None (the plane); a floating-base robot on
    ``tiles``' boxes otherwise (see "Uneven ground" in the module docstring). ``motor_dynamics``: torque
    actuators with a first-order lag (``_add_actuators``) instead of the native PD / torque ones."""
    root = ET.fromstring(robot.urdf.physics_urdf)
    ext = ET.SubElement(root, "mujoco")
    ET.SubElement(ext, "compiler", _COMPILER)
    try:
        spec = mujoco.MjSpec.from_string(ET.tostring(root, encoding="unicode"))
    except ValueError as exc:
        raise RobotError(f"{robot.name}: MuJoCo cannot load the URDF ({str(exc).splitlines()[0]})") from None
    spec.modelname = robot.name
    spec.option.timestep = robot.timestep_s
    # Semi-implicit Euler with implicit joint damping (eulerdamp, MuJoCo's default): stable for
    # the stiff damping of light links in real URDFs; the Pinocchio proxy integrates the same way.
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_EULER
    if tiles is not None and not robot.floating_base:
        raise RobotError(f"{robot.name}: a robot fixed to the world stands on no ground to make uneven")
    if robot.floating_base:
        _add_floating_base(spec, robot)
        if tiles is not None:
            _add_tiles(spec, robot, tiles)
    else:
        # Fixed-base robots without a world to touch: contacts (self-collision included) are off in
        # every backend, so geometry carries no physics.
        spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
    # A blown-up simulation keeps its NaNs instead of silently restarting from the model's
    # defaults, so the caller can end that episode as diverged.
    spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_AUTORESET
    spec.option.gravity = [0.0, 0.0, -9.81]
    _add_joints_and_sensors(spec, robot)
    _stiffen_mimics(spec, robot)
    _add_actuators(spec, robot, motor_dynamics)
    _add_foot_sensors(spec, robot, tiles)
    return spec


def _add_joints_and_sensors(spec: mujoco.MjSpec, robot: Robot) -> None:
    """Joint friction as a one-step constraint, no actuator-force clamp on the joints, and a position
    and velocity sensor per joint, in ``robot.joint_names`` order."""
    joints = {j.name: j for j in spec.joints}
    # Coulomb friction resolved on the next step's velocity, as in the other backends: MuJoCo's
    # soft frictionloss constraint targets the acceleration -v / (dmax * timeconst / 2), so this
    # timeconst makes that horizon exactly one timestep (>= 2 timesteps, so refsafe keeps it).
    friction_timeconst = 2.0 * robot.timestep_s / FRICTION_DMAX
    for name in robot.joint_names:
        joints[name].solref_friction = [friction_timeconst, 1.0]
        joints[name].solimp_friction = [FRICTION_DMAX, FRICTION_DMAX, 0.001, 0.5, 2.0]
        # The URDF effort becomes a joint actuator-force clamp on import; the actuator's own
        # forcerange below is the one clamp, scaled by torque_limit_scale like every backend's.
        joints[name].actfrclimited = mujoco.mjtLimited.mjLIMITED_FALSE
        spec.add_sensor(
            name=f"{name}_pos",
            type=mujoco.mjtSensor.mjSENS_JOINTPOS,
            objtype=mujoco.mjtObj.mjOBJ_JOINT,
            objname=name,
        )
        spec.add_sensor(
            name=f"{name}_vel",
            type=mujoco.mjtSensor.mjSENS_JOINTVEL,
            objtype=mujoco.mjtObj.mjOBJ_JOINT,
            objname=name,
        )


def _stiffen_mimics(spec: mujoco.MjSpec, robot: Robot) -> None:
    """Each mimic joint (``Robot.mimic_joints``): the joint equality MuJoCo's URDF import makes of its
    <mimic> (q = polycoef[0] + polycoef[1] q_ref), checked, made as stiff as MuJoCo allows, and the
    mimic joint's own limit off (``robots.urdf`` folded it into the joint it follows, so the physics
    URDF gives it none; said here too, so that no redundant limit row ever meets the coupling).

    The equality is a soft constraint, MuJoCo's only kind: its impedance d leaves a fraction of about
    1 - d of the coupling's acceleration unresisted. d = MIMIC_IMPEDANCE = 0.9999, mjMAXIMP (the default
    0.9-0.95 leaves 5-10 %), and a time constant of MIMIC_TIMECONST_STEPS timesteps (the least that
    refsafe keeps) pulls any drift back within a few steps; the parity table's mimic row measures what
    remains (``parity.py``).
    """
    equalities = {e.name1: e for e in spec.equalities if e.type == mujoco.mjtEq.mjEQ_JOINT}
    for joint in robot.mimic_joints:
        eq, mimic = equalities.get(joint.name), joint.mimic
        expected = [mimic.offset, mimic.multiplier, 0.0, 0.0, 0.0]
        if eq is None or eq.name2 != mimic.joint or not np.allclose(eq.data[:5], expected, rtol=0.0, atol=1e-12):
            raise RobotError(f"{robot.name}: MuJoCo did not import the <mimic> of joint '{joint.name}' as expected")
        eq.solref = [MIMIC_TIMECONST_STEPS * robot.timestep_s, 1.0]
        eq.solimp = [MIMIC_IMPEDANCE, MIMIC_IMPEDANCE, 0.001, 0.5, 2.0]
        spec.joint(joint.name).limited = mujoco.mjtLimited.mjLIMITED_FALSE


def mimic_addresses(model: mujoco.MjModel, robot: Robot) -> tuple[np.ndarray, np.ndarray]:
    """(qpos addresses, dof addresses) of ``robot.mimic_joints``, in that order: a backend writes
    them from ``robot.mimic_positions`` wherever it writes the canonical joints, so that a state never
    starts off the coupling (the soft equality would pull it back, with forces no other engine has)."""
    ids = [model.joint(j.name).id for j in robot.mimic_joints]
    return (
        np.array([model.jnt_qposadr[i] for i in ids], dtype=np.int64),
        np.array([model.jnt_dofadr[i] for i in ids], dtype=np.int64),
    )


def _add_actuators(spec: mujoco.MjSpec, robot: Robot, motor_dynamics: bool = False) -> None:
    """One joint actuator per actuated joint: the command semantics of ``pipeline.sim.base``.

    With ``motor_dynamics``, every actuator is instead a torque motor behind a first-order lag, the
    proxy's motor: its input (ctrl) is the saturated torque of the command law, which the backend
    computes at every physics step (``mujoco_backend``, "Actuator dynamics"), its activation the
    applied torque, force = act (gain 1, no bias), dynamics filterexact with the time constant in
    dynprm[0] (per environment; ``MOTOR_DYNPRM_UNSET`` until the backend writes it) and actearly, so
    that a step applies the torque its own update reached (the proxy's order); forcerange is the
    torque limit at rest, which the backend narrows per step for a torque-speed limit.
    """
    for name, kp, kd, limit in zip(robot.actuated, robot.kp, robot.kd, robot.torque_limit, strict=True):
        act = spec.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.gaintype = mujoco.mjtGain.mjGAIN_FIXED
        if motor_dynamics:
            act.gainprm[0] = 1.0
            act.biastype = mujoco.mjtBias.mjBIAS_NONE
            act.dyntype = mujoco.mjtDyn.mjDYN_FILTEREXACT
            act.dynprm[0] = MOTOR_DYNPRM_UNSET
            act.actearly = True
        elif robot.actuator_kind == "pd":
            # force = kp * ctrl - kp * q - kd * qd, explicit under Euler: the PD law at physics rate.
            act.gainprm[0] = kp
            act.biastype = mujoco.mjtBias.mjBIAS_AFFINE
            act.biasprm[:3] = [0.0, -kp, -kd]
        else:
            act.gainprm[0] = 1.0
            act.biastype = mujoco.mjtBias.mjBIAS_NONE
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.forcerange = [-limit, limit]
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_FALSE


def _add_foot_sensors(spec: mujoco.MjSpec, robot: Robot, tiles: TileField | None) -> None:
    """One contact-force sensor per foot (after the joint sensors, whose addresses stay put)."""
    for foot in robot.feet:
        if tiles is None:
            sensor = spec.add_sensor(
                name=foot_sensor(foot.link),
                type=mujoco.mjtSensor.mjSENS_CONTACT,
                objtype=mujoco.mjtObj.mjOBJ_GEOM,
                objname=foot_geom(foot.link),
                reftype=mujoco.mjtObj.mjOBJ_GEOM,
                refname=GROUND,
            )
            # [data fields, reduction, slots], as <contact data="force" reduce="maxforce" num="1"/> compiles
            # (read back from a compiled MJCF): the force of the one sphere-plane contact, contact frame.
            sensor.intprm[:3] = [1 << int(mujoco.mjtConDataField.mjCONDATA_FORCE), _CONTACT_REDUCE_MAXFORCE, 1]
        else:
            # Every contact of the foot with the world body (tiles and plane), summed: netforce, world axes.
            sensor = spec.add_sensor(
                name=foot_sensor(foot.link),
                type=mujoco.mjtSensor.mjSENS_CONTACT,
                objtype=mujoco.mjtObj.mjOBJ_GEOM,
                objname=foot_geom(foot.link),
                reftype=mujoco.mjtObj.mjOBJ_BODY,
                refname=_WORLD,
            )
            sensor.intprm[:3] = [1 << int(mujoco.mjtConDataField.mjCONDATA_FORCE), _CONTACT_REDUCE_NETFORCE, 1]


def _add_floating_base(spec: mujoco.MjSpec, robot: Robot) -> None:
    """Free joint on the base link, a ground plane, one explicit contact pair and one contact sensor
    per foot, and the contact solver options (the module docstring says why each)."""
    roots = list(spec.worldbody.bodies)
    if [b.name for b in roots] != [robot.base_link]:
        raise RobotError(
            f"{robot.name}: the MuJoCo model's root bodies are {[b.name for b in roots]}, not '{robot.base_link}'"
        )
    if FREE_JOINT in robot.joint_names:
        raise RobotError(f"{robot.name}: a joint is named '{FREE_JOINT}', the name of MuJoCo's free joint")
    roots[0].add_freejoint(name=FREE_JOINT)
    # No dynamic collision at all (self-collision included): every geom out of the contype/conaffinity
    # filter, so the only contacts are the explicit foot/ground pairs below.
    for geom in spec.geoms:
        geom.contype = geom.conaffinity = 0
    plane = spec.worldbody.add_geom(name=GROUND, type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0.0, 0.0, 1.0])
    plane.contype = plane.conaffinity = 0
    for foot in robot.feet:
        spheres = [g for g in spec.body(foot.link).geoms if g.type == mujoco.mjtGeom.mjGEOM_SPHERE]
        if (
            len(spheres) != 1
            or not np.allclose(spheres[0].pos, foot.centre_m)
            or not np.isclose(spheres[0].size[0], foot.radius_m)
        ):
            raise RobotError(
                f"{robot.name}: MuJoCo did not import foot '{foot.link}' as one sphere of r = {foot.radius_m} m at {foot.centre_m}"
            )
        spheres[0].name = foot_geom(foot.link)
        mu = robot.ground_friction
        spec.add_pair(
            name=foot_pair(foot.link),
            geomname1=foot_geom(foot.link),
            geomname2=GROUND,
            condim=3,
            friction=[mu, mu, 0.0, 0.0, 0.0],
        )
    opt = spec.option
    opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    opt.impratio = IMPRATIO
    # MuJoCo's defaults, stated: Newton, 100 iterations at most, tolerance 1e-8, no noslip pass.
    opt.solver = mujoco.mjtSolver.mjSOL_NEWTON
    opt.iterations = 100
    opt.tolerance = 1e-8
    opt.noslip_iterations = 0


@dataclass(frozen=True)
class TileField:
    """The tiles of a ``TileGround`` that the MuJoCo model holds: the square grid of tiles (i, j), tile
    (i, j) spanning [i t, (i+1) t) x [j t, (j+1) t) (``TileGround``'s floor(xy / t) indexing), that
    covers +-``half_width_m`` around the origin; one box geom each, whose top is that tile's height."""

    ground: TileGround
    half_width_m: float = TILE_FIELD_HALF_M

    def __post_init__(self):
        if self.half_width_m <= 0:
            raise ValueError(f"half_width_m must be > 0, got {self.half_width_m}")
        if len(self.index) > MAX_TILES:
            raise ValueError(
                f"{len(self.index)} tiles of {self.ground.tile_m} m cover +-{self.half_width_m} m: more than "
                f"MAX_TILES = {MAX_TILES}; use larger tiles or a smaller field"
            )

    @property
    def index(self) -> np.ndarray:
        """(K, 2) int64 tile indices (i, j), row-major: the geoms' order."""
        k = int(np.ceil(self.half_width_m / self.ground.tile_m - 1e-9))
        i, j = np.meshgrid(np.arange(-k, k), np.arange(-k, k), indexing="ij")
        return np.stack([i.ravel(), j.ravel()], axis=1)

    @property
    def centres_m(self) -> np.ndarray:
        """(K, 2) the tiles' centres, xy."""
        return (self.index + 0.5) * self.ground.tile_m

    @property
    def half_height_m(self) -> float:
        return self.ground.amplitude_m + (PLANE_DROP_M + TILE_DEPTH_M) / 2

    @property
    def plane_z_m(self) -> float:
        """Height of the plane beyond the field (below every tile's top)."""
        return -self.ground.amplitude_m - PLANE_DROP_M

    def heights_m(self, env: np.ndarray) -> np.ndarray:
        """(n, K) the tiles' top heights in environments ``env`` (n,): ``TileGround`` at their centres."""
        env = np.asarray(env).reshape(-1)
        return self.ground(np.broadcast_to(self.centres_m, (len(env), *self.centres_m.shape)), env)

    def geom_z_m(self, env: np.ndarray) -> np.ndarray:
        """(n, K) the tile boxes' centre heights (geom_pos z) in environments ``env``."""
        return self.heights_m(env) - self.half_height_m


def tile_geom(i: int, j: int) -> str:
    """The name of tile (i, j)'s box geom."""
    return f"tile_{i}_{j}"


def _add_tiles(spec: mujoco.MjSpec, robot: Robot, tiles: TileField) -> None:
    """Tile boxes in the world body and the feet-only contact filter (the module docstring, "Uneven ground")."""
    spec.geom(GROUND).pos = [0.0, 0.0, tiles.plane_z_m]
    half = tiles.ground.tile_m / 2
    hz = tiles.half_height_m
    for (i, j), (x, y) in zip(tiles.index, tiles.centres_m, strict=True):
        box = spec.worldbody.add_geom(
            name=tile_geom(int(i), int(j)), type=mujoco.mjtGeom.mjGEOM_BOX, size=[half, half, hz], pos=[x, y, -hz]
        )
        # conaffinity only: a tile meets what has a contype (the feet), never another tile or a link.
        box.contype, box.conaffinity = 0, 1
        box.priority, box.condim = 0, 3
        box.friction = [robot.ground_friction, 0.0, 0.0]  # never used: the foot's priority decides
    for foot in robot.feet:
        sphere = spec.geom(foot_geom(foot.link))
        # contype only: a foot meets what has a conaffinity (the tiles), never another foot.
        sphere.contype, sphere.conaffinity = 1, 0
        # Higher priority: the contact takes the foot's condim, friction and solref/solimp (MuJoCo's
        # defaults, as the plane pairs'), so mu is the foot's geom_friction[0] exactly, on both tangents.
        sphere.priority, sphere.condim = FOOT_PRIORITY, 3
        sphere.friction = [robot.ground_friction, 0.0, 0.0]
        sphere.margin = sphere.gap = 0.0


def foot_geom(link: str) -> str:
    """The name of a foot's sphere geom."""
    return f"{link}_sphere"


def foot_pair(link: str) -> str:
    """The name of a foot's contact pair with the ground."""
    return f"{link}_ground"


def foot_sensor(link: str) -> str:
    """The name of a foot's contact sensor."""
    return f"{link}_contact"


def build_model(robot: Robot, tiles: TileField | None = None, motor_dynamics: bool = False) -> mujoco.MjModel:
    try:
        return build_spec(robot, tiles, motor_dynamics).compile()
    except ValueError as exc:
        raise RobotError(f"{robot.name}: MuJoCo cannot compile the model ({str(exc).splitlines()[0]})") from None
