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
"""

from __future__ import annotations

import xml.etree.ElementTree as ET

import mujoco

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
    return spec


def build_model(robot: Robot) -> mujoco.MjModel:
    try:
        return build_spec(robot).compile()
    except ValueError as exc:
        raise RobotError(f"{robot.name}: MuJoCo cannot compile the model ({str(exc).splitlines()[0]})") from None
