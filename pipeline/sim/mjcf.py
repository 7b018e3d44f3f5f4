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
"""

from __future__ import annotations

import xml.etree.ElementTree as ET

import mujoco
import numpy as np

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


def build_spec(robot: Robot) -> mujoco.MjSpec:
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
    if robot.floating_base:
        _add_floating_base(spec, robot)
    else:
        # Fixed-base robots without a world to touch: contacts (self-collision included) are off in
        # every backend, so geometry carries no physics.
        spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
    # A blown-up simulation keeps its NaNs instead of silently restarting from the model's
    # defaults, so the caller can end that episode as diverged.
    spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_AUTORESET
    spec.option.gravity = [0.0, 0.0, -9.81]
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
    for name, kp, kd, limit in zip(robot.actuated, robot.kp, robot.kd, robot.torque_limit, strict=True):
        act = spec.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.gaintype = mujoco.mjtGain.mjGAIN_FIXED
        if robot.actuator_kind == "pd":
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
    for foot in robot.feet:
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
    return spec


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


def foot_geom(link: str) -> str:
    """The name of a foot's sphere geom."""
    return f"{link}_sphere"


def foot_pair(link: str) -> str:
    """The name of a foot's contact pair with the ground."""
    return f"{link}_ground"


def foot_sensor(link: str) -> str:
    """The name of a foot's contact sensor."""
    return f"{link}_contact"


def build_model(robot: Robot) -> mujoco.MjModel:
    try:
        return build_spec(robot).compile()
    except ValueError as exc:
        raise RobotError(f"{robot.name}: MuJoCo cannot compile the model ({str(exc).splitlines()[0]})") from None
