"""PyBullet backend (DIRECT mode): N copies of the robot in one physics client.

PyBullet's defaults disagree with the URDF in ways that measure as 25-35 % acceleration error;
each is undone here and tested:
- inertia is recomputed from collision shapes unless loaded with URDF_USE_INERTIA_FROM_FILE;
- a link without <inertial> gets 1 kg (URDF says massless): set to 0 explicitly;
- changeDynamics(mass=...) recomputes the inertia: mass and localInertiaDiagonal go together;
- default velocity motors hold every joint: disabled before torque control;
- links get 0.04 linear/angular damping: zeroed (on a free base, index -1's damping is the whole
  multibody's: a 0.5 s free fall ends at 4.707 m/s with it, 4.905 = g t without); joint damping is
  applied by us, explicitly;
- torque control does not clamp to the URDF effort: the command is clamped like everywhere else;
- joint speeds are clamped to 100 rad/s (maxJointVelocity): lifted.
Joint damping is an explicit torque -D v, and explicit damping is unstable once h D / M >= 2 (the
xArm7's wrist: D 2 N·m·s/rad on 0.14 g·m², 28.6 at 2 ms; its rollouts reached 1.7e5 rad). So a robot
whose damping is stiff for its step h is sub-stepped: ``damping_substeps`` picks the least k with
(h / k) lambda_max(M^-1 D) < 1 at the default pose (>= every (h / k) D_jj / M_jj; on the xArm7 rho
varies by 1.7 % over the joint range, the margin to 2 covers that and randomised parameters); each
physics step is then k PyBullet steps of h / k under the same held actuator torque (MuJoCo and
Pinocchio hold it over h too), the damping re-read at each; a note says so on stderr. The xArm7 takes
30 and its parity rollouts agree with the others' to 4e-4 rad (8e-4 perturbed); k is 1 on every
shipped robot (Go1 h rho = 0.01), whose steps are bit for bit what they were. Treating the damping
implicitly instead would need M(q) and the bias forces from PyBullet at every step and environment,
and would still be explicit against the friction motor and limit rows that the LCP adds after it.
Coulomb friction is PyBullet's joint friction idiom: a velocity motor with target 0 whose force
is capped at the friction level.
Joint position limits need nothing here: loadURDF gives every revolute and prismatic joint with
lower <= upper a joint-limit constraint, which holds under torque control with the default motors
disabled (measured: 5e-3 rad past the Panda's joint 4 under a saturated 87 N·m push, 8e-3 m on the
cart-pole's slider at 20 N, corrected back by ERP within a few steps; a joint the URDF leaves
unlimited stays so, the physics URDF drops lower = upper = 0 on continuous joints).
tests/sim/test_limits.py checks it for every registered robot. Bullet's limit is not speculative:
it has a row only while the joint is at or past the limit, so a joint that ERP has pushed back a hair
inside gets one step with no limit at all, and a saturated torque carries it past by about
h^2 tau (M^-1)_jj. On light links under a free base that is large: the Go1's hip at 23.7 N·m goes
0.027 rad past, its calf at 35.55 N·m 0.043 rad (airborne), and the cycle repeats every few
control steps.

Floating base (legged robots, ``robot.floating_base``; fixed-base robots take none of this path):
- loaded with a free base. PyBullet's base pose and twist are those of the base link's inertial
  frame: the COM, in the principal axes that URDF_USE_INERTIA_FROM_FILE diagonalised the inertia
  into (on the Go1's trunk, COM 22 mm ahead of the link origin, axes turned 0.5 degrees), quaternion
  xyzw, COM velocity and angular velocity both in world axes. They are converted exactly at the
  boundary to ``BaseState`` (the link frame origin, wxyz, origin velocity in world axes, angular
  velocity in base axes): with c the COM in the link frame and q_c the inertial frame's orientation,
  q = q_com q_c^-1, p = p_com - R c, v = v_com - w x (R c), w_b = R^T w.
- the ground is one static plane body. Collision groups: the plane is GROUND_GROUP, every foot of
  every copy FOOT_GROUP, each colliding with the other only; every other link collides with nothing.
  The copies overlap in space and never touch each other, and nothing but the feet's spheres (the
  only collision geometry ``robots.urdf.floating_at`` leaves) touches the plane; no self-collision
  (loadURDF without URDF_USE_SELF_COLLISION).
- friction: Bullet multiplies the two bodies' coefficients, so the plane carries 1 and each foot its
  mu (``ParamBatch.foot_friction``, per environment and foot); spinning and rolling friction 0 and
  restitution 0 on feet and plane (Bullet multiplies restitutions too).

Bullet's contact model, as PyBullet 3.2.7 sets it up (btMultiBodyConstraintSolver; values read from
its PhysicsServerCommandProcessor and btContactSolverInfo): contacts, joint limits and joint motors are
solved together as one LCP by projected Gauss-Seidel (sequential impulses): 50 iterations, stopping
early below a squared residual of 1e-7, warm started with 0.1 of the last step's impulses. A contact
is a unilateral velocity constraint at the point: a point still apart (within the 0.02 m contact
breaking threshold) may close its gap within the step and no more (speculative); a penetration d (less
a 1e-5 m slop) is pushed out by the velocity bias erp d / h with the contact ERP 0.08 (non-contact
rows, the joint limits, use ERP 0.2), global CFM 0 (rigid), no split impulse for multibodies, contact
stiffness and damping unset (ERP/CFM as above). Friction has two tangent directions per point, its
impulse projected onto the Coulomb disc mu lambda_n (PyBullet's implicit cone friction, on by
default). Friction anchors (a positional spring holding a sticking point where it first touched, with
friction ERP 0.2) are off by default and stay off: static friction is velocity-level.
Every default is kept, none having a measured reason to move (the differences between engines are
reported by the conformance suite, not tuned away). Measured on the Go1: standing in the stand pose,
the feet carry m g to 3e-6 and sit 1e-5 m deep (the slop); with a stance balanced for the slope, the
onset of sliding is at atan(mu) (mu 0.4: at 0.98 atan(mu) it holds, at 1.02 atan(mu) it slides 91 mm
in 1.5 s, rigid Coulomb says 90). In a stance that asks its rear feet for more than mu, 500
iterations, contact ERP 0.2 or a 0.85 warm start moved the 28 mm slip by 0.1 mm at most, anchors made
it 110 mm. One artefact kept: standing still, the base creeps about 0.2 mm/s (0.42 mm down, 0.36 mm
sideways in 2 s) because the early stop leaves the joint-friction motor rows, coupled through the
contacts, short of converged; 500 iterations without the residual stop end it (0.007 mm) at 4.5 times
the cost per step. ``foot_contacts`` sums the normal force (applied impulse / h) of each foot's
points against the plane at the last physics step; ``set_ground_slope`` tilts the one gravity of the
client, so all environments share one slope.
"""

from __future__ import annotations

import math
import os
import sys
import tempfile
import xml.etree.ElementTree as ET

import numpy as np

from pipeline.sim.quiet import quiet_c_stdout

with quiet_c_stdout():  # the import prints a build banner
    import pybullet as pb
    from pybullet_utils.bullet_client import BulletClient

from pipeline.sim.base import (
    BaseState,
    FootContacts,
    JointState,
    Simulator,
    UnsupportedParamError,
    actuator_torque,
    gravity_in_plane,
)
from pipeline.sim.reference import RigidBodyReference
from randomization import ParamBatch
from robots import Robot, RobotError

GROUND_GROUP = 1
"""Collision group of the ground plane; it collides with FOOT_GROUP only."""
FOOT_GROUP = 2
"""Collision group of every foot of every copy; it collides with GROUND_GROUP only, so the copies,
which overlap in space, never touch each other, and no other link touches anything."""
ENV_SPACING_M = 2.0
"""Floating-base copies stand on a grid this far apart (each copy's world frame is offset by its grid
point, which the canonical state never shows). They could share one spot -- collision filtering keeps
them from touching -- but Bullet's broadphase would still pair every copy's link AABBs with every
other's before the filter: measured 250 us per environment and physics step at 100 Go1 copies."""
MIMIC_ERP = 1.0
"""Position feedback of the mimic gear constraints: the whole error corrected in one step. Measured on
the Panda's fingers (perturbed parity rollout): max |q_mimic - q_ref| 2.3e-5 m with 0 (velocity only),
1.1e-5 with Bullet's 0.2, 3.0e-6 with 1.0, stable also under fast passive motion."""
MIMIC_MAX_FORCE = 1e9
"""N or N·m: the gear constraints' force bound, far above any coupling force (effectively unbounded)."""
LIFT_M = 100.0
"""How far ``forward_dynamics`` lifts floating bases for its step: clear of the ground (contacts
bypassed); the dynamics of a free base do not depend on where it is."""


def _with_colliders(urdf_text: str) -> str:
    """Give every link a collision shape (a 1 mm sphere where it has none).

    PyBullet ignores changeDynamics (joint damping, mass, inertia) on a link without a collider —
    silently. Links lose their colliders when mesh geometry is dropped, so without this the
    URDF's own joint damping would act on top of ours and mass perturbations would not apply.
    Collisions are disabled and inertia comes from the file, so the sphere changes no physics.
    """
    root = ET.fromstring(urdf_text)
    for link in root.findall("link"):
        if link.find("collision") is None:
            collision = ET.SubElement(link, "collision")
            ET.SubElement(ET.SubElement(collision, "geometry"), "sphere", radius="0.001")
    return ET.tostring(root, encoding="unicode")


def _unit(quat: np.ndarray) -> np.ndarray:
    return quat / np.linalg.norm(quat, axis=-1, keepdims=True)


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton products a b of (..., 4) quaternions, scalar first."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def _quat_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices of (..., 4) unit quaternions, scalar first."""
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=-1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=-1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1),
        ],
        axis=-2,
    )


_XYZW = [1, 2, 3, 0]
"""Index a wxyz quaternion with this to get PyBullet's xyzw (and _WXYZ back)."""
_WXYZ = [3, 0, 1, 2]


def _grid_offsets(n: int) -> np.ndarray:
    """(n, 3) points of a square grid ``ENV_SPACING_M`` apart in the ground plane."""
    side = math.ceil(math.sqrt(n))
    k = np.arange(n)
    return np.column_stack([(k % side) * ENV_SPACING_M, (k // side) * ENV_SPACING_M, np.zeros(n)])


DAMPING_RULE = 1.0
"""PyBullet steps a robot's physics step h in k sub-steps, k the least with (h / k) rho < DAMPING_RULE,
rho = lambda_max(M^-1 D) (``damping_substeps``). Explicit damping is stable below 2: the rest is margin
for poses and parameters other than nominal (on the xArm7, rho varies by 1.7 % over its joint range)."""
MAX_DAMPING_SUBSTEPS = 100
"""No more sub-steps than this: a joint that needs more (damping on a near-massless link) stays
unstable, and parity says so (``parity.explicit_damping_warnings``)."""
_NOTED: set[tuple[str, int]] = set()
"""(robot, sub-steps) already noted on stderr in this process: one note, not one per simulator."""


def damping_substeps(robot: Robot) -> tuple[int, float, str]:
    """(k, h D_jj / M_jj, joint): PyBullet sub-steps per physics step, and the worst joint's ratio at h.

    M is the joint-space inertia at the default pose (the URDF's, nominal parameters) and D the URDF
    damping. k is chosen on rho = lambda_max(M^-1 D), the stability bound of explicit damping on the
    coupled joints, which is at least every D_jj / M_jj: (h / k) D_jj / M_jj < DAMPING_RULE on every
    joint. 1 wherever h rho < 1, which is every shipped robot (the largest: Go1 0.01)."""
    ref = RigidBodyReference(robot)
    inertia = ref.joint_inertia(np.array(robot.default_pose))
    root = np.sqrt(ref.joint_damping)
    # lambda_max(M^-1 D) = lambda_max(D^1/2 M^-1 D^1/2), a symmetric matrix (pinv: a joint moving
    # only massless links has no inertia at all, and no damping step to be unstable).
    rho = float(np.linalg.eigvalsh(root[:, None] * np.linalg.pinv(inertia) * root[None, :]).max())
    diag = np.diag(inertia)
    ratio = np.divide(robot.timestep_s * ref.joint_damping, diag, out=np.zeros_like(diag), where=diag > 0)
    worst = int(np.argmax(ratio))
    k = math.floor(robot.timestep_s * rho / DAMPING_RULE) + 1
    return min(k, MAX_DAMPING_SUBSTEPS), float(ratio[worst]), robot.joint_names[worst]


def substep_note(robot: Robot, chosen: tuple[int, float, str] | None = None) -> str | None:
    """One line saying how PyBullet sub-steps this robot (``chosen``: its ``damping_substeps``, when
    already computed), or None when it takes single steps."""
    k, ratio, joint = chosen or damping_substeps(robot)
    if k == 1:
        return None
    h_ms = 1e3 * robot.timestep_s
    return (
        f"PyBullet takes {k} sub-steps of {h_ms / k:.3g} ms per {h_ms:g} ms physics step: its "
        f"explicit joint damping needs h D / M < {DAMPING_RULE:g} ({joint}: {ratio:.3g} at {h_ms:g} ms, "
        f"{ratio / k:.3g} at {h_ms / k:.3g} ms)"
    )


class PybulletSimulator(Simulator):
    name = "pybullet"
    # PyBullet cannot move a loaded link's inertial frame, and has no rotor inertia.
    supported_params = frozenset(
        {
            "link_mass_scale",
            "link_inertia_scale",
            "joint_damping_delta",
            "joint_friction_delta",
            "pd_gain_scale",
            "torque_limit_scale",
            "foot_friction_scale",
        }
    )

    def __init__(self, robot: Robot, num_envs: int):
        super().__init__(robot, num_envs)
        with quiet_c_stdout():
            self.client = BulletClient(connection_mode=pb.DIRECT)
        c = self.client
        c.setGravity(0, 0, -9.81)
        self._use_damping_substeps()  # sets the PyBullet time step
        fd, path = tempfile.mkstemp(suffix=".urdf")
        try:
            with os.fdopen(fd, "w") as fh:
                fh.write(_with_colliders(robot.urdf.physics_urdf))
            flags = pb.URDF_USE_INERTIA_FROM_FILE
            fixed = not robot.floating_base
            with quiet_c_stdout():  # "No inertial data for link" is handled below
                self.bodies = [c.loadURDF(path, useFixedBase=fixed, flags=flags) for _ in range(num_envs)]
        except pb.error as exc:
            raise RobotError(f"{robot.name}: PyBullet cannot load the URDF ({exc})") from None
        finally:
            os.unlink(path)
        self._offset_w = _grid_offsets(num_envs) if robot.floating_base else np.zeros((num_envs, 3))
        """(N, 3) m: where each copy's world frame sits in the shared physics world (``ENV_SPACING_M``)."""
        body = self.bodies[0]
        index = {c.getJointInfo(body, j)[1].decode(): j for j in range(c.getNumJoints(body))}
        link_index = {c.getJointInfo(body, j)[12].decode(): j for j in range(c.getNumJoints(body))}
        link_index[c.getBodyInfo(body)[0].decode()] = -1
        self._joints = [index[n] for n in robot.joint_names]
        self._act_joints = [self._joints[k] for k in robot.actuated_index]
        self._mimic_joints = [index[j.name] for j in robot.mimic_joints]
        """PyBullet joint indices of ``robot.mimic_joints`` (``_couple_mimics``)."""
        self._links = [link_index[n] for n in robot.link_names]
        massive = {li.name for li in robot.urdf.inertials}
        self._nominal_inertia_diag = {}
        for b in self.bodies:
            for name, li in link_index.items():
                # On a free base, index -1 is the base link, whose damping is the whole multibody's.
                c.changeDynamics(b, li, linearDamping=0.0, angularDamping=0.0, jointDamping=0.0)
                # PyBullet silently clamps joint speeds to 100 rad/s by default. A separate call on
                # purpose: given together with jointDamping, PyBullet drops the jointDamping (measured).
                c.changeDynamics(b, li, maxJointVelocity=1e6)
                if name not in massive:
                    c.changeDynamics(b, li, mass=0.0, localInertiaDiagonal=[0.0, 0.0, 0.0])
                # Robots of different environments overlap in space: no collisions at all (the feet
                # of a floating robot are let back in against the ground below).
                c.setCollisionFilterGroupMask(b, li, 0, 0)
            c.setJointMotorControlArray(b, self._joints, pb.VELOCITY_CONTROL, forces=[0.0] * len(self._joints))
            if self._mimic_joints:
                self._couple_mimics(b)
        for name, li in zip(robot.link_names, self._links, strict=True):
            self._nominal_inertia_diag[name] = np.array(c.getDynamicsInfo(body, li)[2])
        self._friction = np.zeros((num_envs, robot.n_joints))
        self._damping = np.zeros((num_envs, robot.n_joints))
        self._link_forces: np.ndarray | None = None
        """(N, L, 3) world forces held at the links' COMs (``apply_link_forces``); None: none."""
        if robot.floating_base:
            self._setup_floating_base(link_index)
        self._apply_params(self.params, np.arange(num_envs))

    def _couple_mimics(self, body: int) -> None:
        """One gear constraint per mimic joint of ``body``: q_mimic = m q_ref + c (``robot.mimic_joints``).

        Bullet's btMultiBodyGearConstraint is the velocity row v_A + r v_B = 0 with, given an erp, the
        position error (q_A + r q_B) - relativePositionTarget fed back like a joint limit's. With A the
        mimic, B the joint it follows, r = -m and target c it is the mimic relation. It is solved with
        the other constraint rows (limits, friction motors) by the same iterative LCP, so it holds to
        that solve's tolerance (the parity table's mimic row measures it). The mimic's own velocity motor
        is off (no hold) and it has no damping (``robots.urdf`` folded its damping and friction into the
        joint it follows); maxForce MIMIC_MAX_FORCE N or N·m: never the bound of the coupling."""
        c = self.client
        c.setJointMotorControlArray(
            body, self._mimic_joints, pb.VELOCITY_CONTROL, forces=[0.0] * len(self._mimic_joints)
        )
        index = dict(zip(self.robot.joint_names, self._joints, strict=True))
        for joint, link in zip(self.robot.mimic_joints, self._mimic_joints, strict=True):
            mimic = joint.mimic
            cid = c.createConstraint(
                body, link, body, index[mimic.joint], pb.JOINT_GEAR, [0, 0, 1], [0, 0, 0], [0, 0, 0]
            )
            c.changeConstraint(
                cid,
                gearRatio=-mimic.multiplier,
                relativePositionTarget=mimic.offset,
                erp=MIMIC_ERP,
                maxForce=MIMIC_MAX_FORCE,
            )

    def mimic_state(self) -> tuple[np.ndarray, np.ndarray]:
        """(N, M) positions and velocities of ``robot.mimic_joints`` as PyBullet has them (their own
        joints, held to the relation by gear constraints)."""
        pos = np.empty((self.num_envs, len(self._mimic_joints)))
        vel = np.empty_like(pos)
        for i, b in enumerate(self.bodies):
            states = self.client.getJointStates(b, self._mimic_joints) if self._mimic_joints else []
            pos[i] = [s[0] for s in states]
            vel[i] = [s[1] for s in states]
        return pos, vel

    def _use_damping_substeps(self) -> None:
        """Set the PyBullet time step h / k (``damping_substeps``), noting k > 1 once on stderr."""
        chosen = damping_substeps(self.robot)
        self.damping_substeps = chosen[0]
        """PyBullet steps per physics step of the robot: 1 unless its damping is stiff for h."""
        self.bullet_dt_s = self.robot.timestep_s / self.damping_substeps
        self.client.setTimeStep(self.bullet_dt_s)
        note = substep_note(self.robot, chosen)
        if note is not None and (self.robot.name, self.damping_substeps) not in _NOTED:
            _NOTED.add((self.robot.name, self.damping_substeps))
            print(f"note: {self.robot.name}: {note}", file=sys.stderr)

    def _setup_floating_base(self, link_index: dict[str, int]) -> None:
        """The ground plane, the feet's contact properties, and the base's inertial frames."""
        c, r = self.client, self.robot
        self._feet = [link_index[f.link] for f in r.feet]
        self.plane = c.createMultiBody(baseMass=0.0, baseCollisionShapeIndex=c.createCollisionShape(pb.GEOM_PLANE))
        # Bullet combines the two bodies' coefficients by product: the plane carries 1, each foot mu.
        c.changeDynamics(
            self.plane, -1, lateralFriction=1.0, spinningFriction=0.0, rollingFriction=0.0, restitution=0.0
        )
        c.setCollisionFilterGroupMask(self.plane, -1, GROUND_GROUP, FOOT_GROUP)
        for b in self.bodies:
            for foot in self._feet:
                c.changeDynamics(b, foot, spinningFriction=0.0, rollingFriction=0.0, restitution=0.0)
                c.setCollisionFilterGroupMask(b, foot, FOOT_GROUP, GROUND_GROUP)
        # PyBullet's base pose and velocity are those of the base link's inertial frame (its COM, in
        # the principal axes that URDF_USE_INERTIA_FROM_FILE diagonalised the inertia into).
        frames = [c.getDynamicsInfo(b, -1)[3:5] for b in self.bodies]
        self._com_pos = np.array([f[0] for f in frames])
        """(N, 3) the base COM in the base link frame."""
        self._com_quat = np.array([f[1] for f in frames])[:, _WXYZ]
        """(N, 4) the base inertial frame's orientation in the base link frame, wxyz."""
        self._com_quat_inv = self._com_quat * np.array([1.0, -1.0, -1.0, -1.0])
        self._quat_ref = np.tile([1.0, 0.0, 0.0, 0.0], (self.num_envs, 1))
        """(N, 4) each base's quaternion as last written or stepped: PyBullet hands its orientation back
        through a rotation matrix, which loses the quaternion's sign, so the canonical one takes the
        sign nearer this, tracked at every physics step; it then runs on continuously from the reset
        value, as a free joint's quaternion does in MuJoCo."""
        self._foot_force = np.zeros((self.num_envs, len(self._feet)))
        self._contacts_read = True
        """Whether ``_foot_force`` holds the last physics step's contacts (read lazily after a step)."""

    # --- state

    def reset(self, state: JointState, env_ids: np.ndarray | None = None) -> None:
        ids = self._ids(env_ids)
        self._check_state(state, len(ids))
        if self._link_forces is not None:  # a reset clears its environments' pushes (as MuJoCo's does)
            self._link_forces[ids] = 0.0
            if not np.any(self._link_forces):
                self._link_forces = None
        if self.robot.floating_base:
            self._read_contacts()  # keep the other environments' last contacts
            self._foot_force[ids] = 0.0  # no physics step since
            self._quat_ref[ids] = _unit(state.base.quat_wxyz)
        self._write_state(state, ids)

    def _write_state(self, state: JointState, ids: np.ndarray) -> None:
        for k, i in enumerate(ids):
            for j, q, v in zip(self._joints, state.joint_pos[k], state.joint_vel[k], strict=True):
                self.client.resetJointState(self.bodies[i], j, q, v)
        if self._mimic_joints:  # derived coordinates, started on their coupling
            mimic_pos = self.robot.mimic_positions(state.joint_pos)
            mimic_vel = self.robot.mimic_velocities(state.joint_vel)
            for k, i in enumerate(ids):
                for j, q, v in zip(self._mimic_joints, mimic_pos[k], mimic_vel[k], strict=True):
                    self.client.resetJointState(self.bodies[i], j, q, v)
        if state.base is not None:
            self._write_com(ids, *self._to_com(state.base, ids))

    def _write_com(self, ids: np.ndarray, pos: np.ndarray, quat_xyzw: np.ndarray, vel: np.ndarray, omega: np.ndarray):
        for k, i in enumerate(ids):
            self.client.resetBasePositionAndOrientation(self.bodies[i], pos[k].tolist(), quat_xyzw[k].tolist())
            self.client.resetBaseVelocity(self.bodies[i], vel[k].tolist(), omega[k].tolist())

    def _read_com(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """PyBullet's own base state: COM position, inertial-frame quaternion (xyzw), COM velocity
        and angular velocity, all world frame, (N, ...)."""
        c = self.client
        poses = [c.getBasePositionAndOrientation(b) for b in self.bodies]
        twists = [c.getBaseVelocity(b) for b in self.bodies]
        return (
            np.array([p[0] for p in poses]),
            np.array([p[1] for p in poses]),
            np.array([t[0] for t in twists]),
            np.array([t[1] for t in twists]),
        )

    def _to_com(self, base: BaseState, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Canonical base state -> PyBullet's (see ``_read_com``)."""
        quat = _unit(base.quat_wxyz)
        rot = _quat_matrix(quat)
        lever = np.einsum("nij,nj->ni", rot, self._com_pos[ids])  # base origin -> COM, world axes
        omega = np.einsum("nij,nj->ni", rot, base.ang_vel_b)
        com_quat = _quat_mul(quat, self._com_quat[ids])
        return (
            base.pos_w + self._offset_w[ids] + lever,
            com_quat[:, _XYZW],
            base.lin_vel_w + np.cross(omega, lever),
            omega,
        )

    def _base_quat(self, com_quat_xyzw: np.ndarray) -> np.ndarray:
        """(N, 4) the base frame's quaternion (wxyz) of PyBullet's inertial-frame one, its sign the
        one nearer ``_quat_ref``."""
        quat = _quat_mul(com_quat_xyzw[:, _WXYZ], self._com_quat_inv)
        quat[np.sum(quat * self._quat_ref, axis=1) < 0.0] *= -1.0
        return quat

    def _track_orientation(self) -> None:
        poses = [self.client.getBasePositionAndOrientation(b)[1] for b in self.bodies]
        self._quat_ref = self._base_quat(np.array(poses))

    def _from_com(self, pos, quat_xyzw, vel, omega) -> BaseState:
        """PyBullet's base state (see ``_read_com``) -> canonical."""
        quat = self._base_quat(quat_xyzw)
        rot = _quat_matrix(quat)
        lever = np.einsum("nij,nj->ni", rot, self._com_pos)
        return BaseState(
            pos - self._offset_w - lever, quat, vel - np.cross(omega, lever), np.einsum("nji,nj->ni", rot, omega)
        )

    def _joint_state(self) -> tuple[np.ndarray, np.ndarray]:
        pos = np.empty((self.num_envs, self.robot.n_joints))
        vel = np.empty_like(pos)
        for i, b in enumerate(self.bodies):
            states = self.client.getJointStates(b, self._joints)
            pos[i] = [s[0] for s in states]
            vel[i] = [s[1] for s in states]
        return pos, vel

    def state(self) -> JointState:
        pos, vel = self._joint_state()
        if not self.robot.floating_base:
            return JointState(pos, vel)
        return JointState(pos, vel, self._from_com(*self._read_com()))

    # --- stepping

    def _apply_joint_torque(self, joint_torque: np.ndarray, joint_vel: np.ndarray) -> None:
        """Raw joint torques (N, J) plus explicit viscous damping, set for the next stepSimulation."""
        total = joint_torque - self._damping * joint_vel
        for i, b in enumerate(self.bodies):
            self.client.setJointMotorControlArray(b, self._joints, pb.TORQUE_CONTROL, forces=total[i].tolist())

    def _apply_held_forces(self) -> None:
        """The ``apply_link_forces`` forces, for the next stepSimulation (which clears them)."""
        c = self.client
        for i, k in np.argwhere(np.any(self._link_forces != 0.0, axis=2)):
            b, link = self.bodies[i], self._links[k]
            # At the link's COM, the very point Bullet takes torques about: a pure force.
            com = c.getBasePositionAndOrientation(b)[0] if link == -1 else c.getLinkState(b, link)[0]
            c.applyExternalForce(b, link, self._link_forces[i, k].tolist(), com, pb.WORLD_FRAME)

    def step(self, command: np.ndarray, n_substeps: int | np.ndarray | None = None) -> None:
        command = self._check_command(command)
        idx = self.robot.actuated_index
        # One physics client steps every environment's body at once.
        for _ in range(self._common_substeps(n_substeps)):
            pos, vel = self._joint_state()
            torque = np.zeros_like(pos)
            torque[:, idx] = actuator_torque(self.robot, self.params, command, pos, vel)
            self._physics_step(torque, vel)
        if self.robot.floating_base:
            self._contacts_read = False

    def _physics_step(self, torque: np.ndarray, vel: np.ndarray) -> None:
        """One physics step h of the robot: ``damping_substeps`` PyBullet steps, the actuator torque
        held over all of them (as MuJoCo and Pinocchio hold it over h), the explicit damping taken at
        each one's own velocity. With 1, exactly the one step that the shipped robots always took."""
        for k in range(self.damping_substeps):
            if k:
                _, vel = self._joint_state()
            self._apply_joint_torque(torque, vel)
            if self._link_forces is not None:
                self._apply_held_forces()
            self.client.stepSimulation()
            if self.robot.floating_base:
                self._track_orientation()

    def apply_link_forces(self, forces_n: np.ndarray) -> None:
        forces = np.asarray(forces_n, dtype=np.float64)
        expected = (self.num_envs, len(self.robot.link_names), 3)
        if forces.shape != expected:
            raise ValueError(f"link forces have shape {forces.shape}, expected {expected}")
        # Held until replaced (as MuJoCo's xfrc_applied is); PyBullet's own last one stepSimulation.
        self._link_forces = forces.copy() if np.any(forces) else None

    # --- ground contact

    def _read_contacts(self) -> None:
        """Sum each foot's normal forces against the plane at the last physics step, once per step."""
        if self._contacts_read:
            return
        self._foot_force[:] = 0.0
        column = {link: f for f, link in enumerate(self._feet)}
        for i, b in enumerate(self.bodies):
            # (contactFlag, bodyA, bodyB, linkA, linkB, ..., normalForce at 9, ...): B is the robot.
            for point in self.client.getContactPoints(bodyA=self.plane, bodyB=b):
                self._foot_force[i, column[point[4]]] += point[9]
        self._contacts_read = True

    def foot_contacts(self) -> FootContacts:
        if not self.robot.floating_base:
            return super().foot_contacts()
        self._read_contacts()
        return FootContacts(self._foot_force.copy(), self._foot_force > 0.0)

    def set_ground_slope(self, slope_rad: np.ndarray) -> None:
        if not self.robot.floating_base:
            super().set_ground_slope(slope_rad)
        slope = np.broadcast_to(np.asarray(slope_rad, dtype=np.float64).reshape(-1), (self.num_envs,))
        if np.any(slope != slope[0]):
            raise UnsupportedParamError(
                f"the {self.name} backend has one gravity per physics client, shared by all environments: it "
                "cannot tilt the ground differently per environment (different slopes)"
            )
        self.client.setGravity(*gravity_in_plane(slope[:1])[0].tolist())

    # --- dynamics

    def forward_dynamics(self, state: JointState, joint_torque: np.ndarray) -> np.ndarray:
        # PyBullet has no forward-dynamics call: take one semi-implicit Euler step from the state and
        # read a = (v' - v) / h, which exercises the very path that step() uses.
        self._check_state(state, self.num_envs)
        if self.robot.floating_base:
            return self._floating_dynamics(state, joint_torque)
        saved = self.state()
        self.reset(state)
        self._apply_joint_torque(joint_torque, state.joint_vel)
        self.client.stepSimulation()
        after = self.state()
        self.reset(saved)
        return (after.joint_vel - state.joint_vel) / self.bullet_dt_s  # one PyBullet step

    def _floating_dynamics(self, state: JointState, joint_torque: np.ndarray) -> np.ndarray:
        """(N, 6 + J): one step as above, taken with the bases lifted LIFT_M clear of the ground (no
        contacts), its COM accelerations converted to the canonical base frame exactly:
        with r = R c (base origin -> COM, world) and w the world angular velocity,
        d/dt lin_vel_w = a_com - dw/dt x r - w x (w x r), d/dt ang_vel_b = R^T dw/dt.
        The world is restored from a saveState snapshot: positions, velocities and contact points bit
        for bit, so the next step is the one it would have been (3 ms a Go1 to save)."""
        h, ids = self.bullet_dt_s, np.arange(self.num_envs)
        saved = self.client.saveState()  # the whole world, contact points (warm start) included
        b = state.base
        lifted = BaseState(b.pos_w + np.array([0.0, 0.0, LIFT_M]), b.quat_wxyz, b.lin_vel_w, b.ang_vel_b)
        self._write_state(JointState(state.joint_pos, state.joint_vel, lifted), ids)
        _, quat0, vel0, omega0 = self._read_com()
        self._apply_joint_torque(joint_torque, state.joint_vel)
        self.client.stepSimulation()
        _, joint_vel = self._joint_state()
        _, _, vel1, omega1 = self._read_com()
        self.client.restoreState(saved)
        self.client.removeState(saved)
        rot = _quat_matrix(_quat_mul(quat0[:, _WXYZ], self._com_quat_inv))
        lever = np.einsum("nij,nj->ni", rot, self._com_pos)
        alpha = (omega1 - omega0) / h
        lin = (vel1 - vel0) / h - np.cross(alpha, lever) - np.cross(omega0, np.cross(omega0, lever))
        ang = np.einsum("nji,nj->ni", rot, alpha)
        return np.hstack([lin, ang, (joint_vel - state.joint_vel) / h])

    def _apply_params(self, params: ParamBatch, env_ids: np.ndarray) -> None:
        r, c = self.robot, self.client
        mass = params.link_mass_kg(r)
        factor = params.link_inertia_factor()
        for k, i in enumerate(env_ids):
            b = self.bodies[i]
            for li, (name, link) in enumerate(zip(r.link_names, self._links, strict=True)):
                # Mass and inertia in one call: PyBullet recomputes the inertia on a mass change.
                diag = (self._nominal_inertia_diag[name] * factor[k, li]).tolist()
                c.changeDynamics(b, link, mass=float(mass[k, li]), localInertiaDiagonal=diag)
            friction = params.joint_friction(r)[k]
            c.setJointMotorControlArray(
                b,
                self._joints,
                pb.VELOCITY_CONTROL,
                targetVelocities=[0.0] * len(self._joints),
                forces=friction.tolist(),
            )
            self._friction[i] = friction
            self._damping[i] = params.joint_damping(r)[k]
        if r.floating_base:
            mu = params.foot_friction(r)
            for k, i in enumerate(env_ids):
                for f, foot in enumerate(self._feet):
                    c.changeDynamics(self.bodies[i], foot, lateralFriction=float(mu[k, f]))

    def engine_dynamics(self, env: int, link_name: str) -> tuple:
        """PyBullet's getDynamicsInfo for a link of one environment, for read-back in tests."""
        return self.client.getDynamicsInfo(self.bodies[env], self._links[self.robot.link_names.index(link_name)])

    def close(self) -> None:
        if self.client is not None:
            self.client.disconnect()
            self.client = None
