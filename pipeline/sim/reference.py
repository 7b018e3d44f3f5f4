"""Reference rigid-body dynamics: one robot's Pinocchio model at one set of physical parameters.

Parity needs torques and inertias that do not come from any of the backends it compares (test
torques g(q) + M(q) u, tracking torques for rollouts, sliding masks, inertia-sized perturbations).
``RigidBodyReference`` gives them in canonical joint order (``robot.joint_names``), and nothing
about simulation: no state, no integrator, no actuators.

``PinocchioModel`` is the one place that builds Pinocchio models for a robot; the Pinocchio
simulator builds its per-environment models with it too. Traps handled here:
- a URDF continuous joint has nq = 2 (cos, sin) and nv = 1 in Pinocchio, so canonical angles are
  converted at the boundary and unwrapped against the previous angle;
- inertias are perturbed on model copies, recomposed from the URDF's per-link inertials
  (Pinocchio merges fixed-jointed links into their joint's body, so a link's own parameters must
  be re-added, not scaled in the merged body);
- ``aba`` uses ``model.armature`` but not ``model.damping`` or ``model.friction``: viscous damping
  and Coulomb friction are joint torques added by the caller;
- ``crba`` and ``computeMinverse`` fill the upper triangle only;
- URDF mimic joints (``Robot.mimic_joints``) are read as Pinocchio mimic joints (``mimic=True``): no q or
  v entries of their own, so nq and nv count the canonical joints only and the model is the exact
  reduced-coordinate one. Pinocchio 4.1's ``crba`` and ``rnea`` take them, ``aba`` and
  ``computeMinverse`` raise ("does not support Joint Mimic"): ``PinocchioModel.aba`` / ``.minverse``
  are those two, or ``mimic_aba`` / ``mimic_minverse`` built from crba and rnea on such a robot;
- a floating-base robot (``robot.floating_base``) is built with ``pin.JointModelFreeFlyer()`` at its
  root (the physics URDF is rooted at the base link, the Go1's trunk, which becomes the root joint's
  body). Its q starts with [x y z qx qy qz qw] (the quaternion xyzw, scalar last) and its v with
  [linear, angular], both in the base (LOCAL) frame; ``BaseState`` holds a wxyz quaternion, the
  linear velocity in world axes and the angular velocity in base axes, so at the boundary
  lin_vel_w = R v[0:3] and ang_vel_b = v[3:6] (``base_to_pin`` / ``base_from_pin``).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from pipeline.sim.base import BaseState, wrap_to_pi
from randomization import ParamBatch, PhysicsParams
from robots import Robot, RobotError

FOOT_FRAME_SUFFIX = "__foot_sphere"
"""Name suffix of the frame added at each foot sphere's centre (an OP_FRAME on the foot link's joint)."""


def build_pinocchio_model(robot: Robot) -> pin.Model:
    """The robot's Pinocchio model from its physics URDF; a free-flyer root for a floating base; URDF
    mimic joints as Pinocchio mimic joints (no configuration of their own) when the robot has any."""
    try:
        mimic = {"mimic": True} if robot.mimic_joints else {}
        if robot.floating_base:
            return pin.buildModelFromXML(robot.urdf.physics_urdf, pin.JointModelFreeFlyer(), **mimic)
        return pin.buildModelFromXML(robot.urdf.physics_urdf, **mimic)
    except (RuntimeError, ValueError) as exc:
        raise RobotError(f"{robot.name}: Pinocchio cannot load the URDF ({str(exc).splitlines()[0]})") from None


def mimic_aba(model: pin.Model, data: pin.Data, q: np.ndarray, v: np.ndarray, tau: np.ndarray, fext=None):
    """``pin.aba`` for a model with mimic joints, which Pinocchio 4.1's aba refuses: a = M^-1 (tau - b)
    with M from ``crba`` (armature included) and b from ``rnea`` at zero acceleration, both of which
    take mimic joints. That is the reduced-coordinate dynamics G^T M_full G a = G^T (tau - b_full) of
    q_full = G q + c, exact (measured against the projection on the Panda: M to 0, b to 1e-14)."""
    mass = _mimic_crba(model, data, q)
    zero = np.zeros(model.nv)
    bias = pin.rnea(model, data, q, v, zero) if fext is None else pin.rnea(model, data, q, v, zero, fext)
    return np.linalg.solve(mass, tau - bias)


def mimic_minverse(model: pin.Model, data: pin.Data, q: np.ndarray) -> np.ndarray:
    """``pin.computeMinverse`` for a model with mimic joints (which it refuses): the full inverse of
    crba's M (armature included), symmetric."""
    return np.linalg.inv(_mimic_crba(model, data, q))


def _mimic_crba(model: pin.Model, data: pin.Data, q: np.ndarray) -> np.ndarray:
    """M(q) (full, symmetric, armature included) of a model with mimic joints, from ``crba``.

    Trap, measured on Pinocchio 4.1: with a mimic joint, crba does not clear ``data.Fcrb`` before it
    accumulates into it, so on a Data it has used before, the entries coupling a joint *below* the mimic
    to the joints above it carry the previous call's values (6e-5 to 1e-2 off on the test arm; exact on a
    fresh Data, and on the Panda, whose mimic finger carries no joint). Zeroing Fcrb first makes every
    call equal to a fresh Data's, bit for bit (checked against the G^T M G projection)."""
    for block in data.Fcrb:
        block[:, :] = 0.0
    mass = pin.crba(model, data, q)
    return np.triu(mass) + np.triu(mass, 1).T  # crba fills the upper triangle only


class PinocchioModel:
    """A robot's nominal Pinocchio model, the map between canonical joint vectors and Pinocchio's
    configuration (q, length nq) and velocity (v, length nv) vectors, and models at given
    physical parameters."""

    def __init__(self, robot: Robot):
        self.robot = robot
        self.model = build_pinocchio_model(robot)
        """The nominal model, as Pinocchio reads the URDF (plus, for a floating robot, a frame at each
        foot sphere added below; never modified after that)."""
        m = self.model
        self.joint_ids = [m.getJointId(n) for n in robot.joint_names]
        self.q_idx = np.array([m.idx_qs[i] for i in self.joint_ids])
        """Per canonical joint: its first index in q."""
        self.v_idx = np.array([m.idx_vs[i] for i in self.joint_ids])
        """Per canonical joint: its index in v ("v-order")."""
        self.continuous = np.array([m.nqs[i] == 2 for i in self.joint_ids])
        """Per canonical joint: a continuous joint, (cos, sin) in q."""
        mimic = bool(robot.mimic_joints)
        self.aba = mimic_aba if mimic else pin.aba
        """Forward dynamics on this robot's models: ``pin.aba``, or ``mimic_aba`` with mimic joints."""
        self.minverse = mimic_minverse if mimic else pin.computeMinverse
        """M^-1 (upper triangle at least): ``pin.computeMinverse``, or ``mimic_minverse`` with mimic joints."""
        self.floating = robot.floating_base
        self.foot_frames: list[int] = []
        """Per foot (``robot.feet`` order): the id of a frame at its sphere's centre (floating robots)."""
        self.foot_joints = np.zeros(0, dtype=np.int64)
        """Per foot: the joint its sphere rides on."""
        self.foot_radius_m = np.array([f.radius_m for f in robot.feet], dtype=float)
        if self.floating:
            if m.joints[1].shortname() != "JointModelFreeFlyer" or m.idx_qs[1] != 0 or m.idx_vs[1] != 0:
                raise RobotError(f"{robot.name}: the Pinocchio model's root is not a free flyer at q[0:7], v[0:6]")
            # Frames added to the nominal model reach every copy (compose); they do not change dynamics.
            for foot in robot.feet:
                link = m.frames[m.getFrameId(foot.link, pin.FrameType.BODY)]  # a reference: used before addFrame
                centre = pin.SE3(link.placement) * pin.SE3(np.eye(3), np.array(foot.centre_m, dtype=float))
                frame = pin.Frame(foot.link + FOOT_FRAME_SUFFIX, int(link.parentJoint), centre, pin.FrameType.OP_FRAME)
                self.foot_frames.append(int(m.addFrame(frame, False)))
            self.foot_joints = np.array([m.frames[f].parentJoint for f in self.foot_frames], dtype=np.int64)
        # Each massive moving link: the joint it rides on and its placement in that joint's frame.
        # A floating base's own links (the trunk and what is bolted to it) ride the root joint (1).
        # Copies: ``m.frames[k]`` and its placement are references into the model's frame vector,
        # which ``addFrame`` reallocates.
        self.link_frames: list[tuple[int, pin.SE3]] = []
        for name in robot.link_names:
            frame = m.frames[m.getFrameId(name, pin.FrameType.BODY)]
            self.link_frames.append((int(frame.parentJoint), pin.SE3(frame.placement)))

    def to_pin_q(self, joint_pos: np.ndarray, base_q: np.ndarray | None = None) -> np.ndarray:
        """Pinocchio configuration (nq,) of canonical joint positions (J,); a floating base at
        ``base_q`` (7,) (a row of ``base_to_pin``), or upright at the origin when None."""
        q = pin.neutral(self.model)
        if base_q is not None:
            q[:7] = base_q
        for k, (iq, cont) in enumerate(zip(self.q_idx, self.continuous, strict=True)):
            if cont:
                q[iq], q[iq + 1] = np.cos(joint_pos[k]), np.sin(joint_pos[k])
            else:
                q[iq] = joint_pos[k]
        return q

    def from_pin_q(self, q: np.ndarray, previous: np.ndarray) -> np.ndarray:
        """Canonical joint positions (J,) of a configuration; continuous angles unwrapped against
        ``previous`` (J,)."""
        out = q[self.q_idx].copy()
        c = self.continuous
        if c.any():
            angle = np.arctan2(q[self.q_idx[c] + 1], q[self.q_idx[c]])
            out[c] = previous[c] + wrap_to_pi(angle - previous[c])
        return out

    def to_pin_v(self, joint_vel: np.ndarray, base_v: np.ndarray | None = None) -> np.ndarray:
        """A v-order vector (nv,) of canonical joint values (J,): velocities, accelerations, torques;
        a floating base's twist ``base_v`` (6,) (a row of ``base_to_pin``) ahead of them, else zeros."""
        v = np.zeros(self.model.nv)
        v[self.v_idx] = joint_vel
        if base_v is not None:
            v[:6] = base_v
        return v

    @staticmethod
    def base_to_pin(base: BaseState) -> tuple[np.ndarray, np.ndarray]:
        """(N, 7) free-flyer configurations [x y z qx qy qz qw] and (N, 6) twists [linear, angular] in
        base axes, of canonical base states (quaternion normalised here)."""
        quat = np.asarray(base.quat_wxyz, dtype=float)
        quat = quat / np.linalg.norm(quat, axis=1, keepdims=True)
        rotation = rotation_of_wxyz(quat)
        q7 = np.concatenate([base.pos_w, quat[:, 1:], quat[:, :1]], axis=1)
        lin_b = np.einsum("nji,nj->ni", rotation, base.lin_vel_w)  # R^T v_w
        return q7, np.concatenate([lin_b, base.ang_vel_b], axis=1)

    @staticmethod
    def base_from_pin(q: np.ndarray, v: np.ndarray) -> BaseState:
        """Canonical base states of (N, nq) configurations and (N, nv) velocities (free flyer first)."""
        quat = np.concatenate([q[:, 6:7], q[:, 3:6]], axis=1)
        lin_w = np.einsum("nij,nj->ni", rotation_of_wxyz(quat), v[:, :3])  # R v_b
        return BaseState(q[:, :3].copy(), quat, lin_w, v[:, 3:6].copy())

    def stand_height_m(self) -> float:
        """Base height (m) at which, upright and in ``robot.default_pose``, the lowest foot sphere
        touches the ground z = 0 (floating robots)."""
        data = self.model.createData()
        q = self.to_pin_q(np.array(self.robot.default_pose))
        pin.framesForwardKinematics(self.model, data, q)
        bottoms = [data.oMf[f].translation[2] - r for f, r in zip(self.foot_frames, self.foot_radius_m, strict=True)]
        return float(-min(bottoms))

    def compose(
        self, mass_kg: np.ndarray, com_m: np.ndarray, inertia_kgm2: np.ndarray, armature: np.ndarray
    ) -> pin.Model:
        """A copy of the nominal model with each joint body recomposed from its links' inertials
        (mass (L,), COM (L, 3) and rotational inertia about the COM (L, 3, 3), link frames, in
        ``robot.link_names`` order) and the joints' armature (J,)."""
        model = self.model.copy()
        composed = {jid: pin.Inertia.Zero() for jid, _ in self.link_frames}
        for li, (jid, placement) in enumerate(self.link_frames):
            composed[jid] = composed[jid] + placement.act(pin.Inertia(mass_kg[li], com_m[li], inertia_kgm2[li]))
        for jid, value in composed.items():
            model.inertias[jid] = value
        model.armature[self.v_idx] = armature
        return model

    def rnea(
        self, model: pin.Model, data: pin.Data, joint_pos: np.ndarray, joint_vel: np.ndarray, joint_acc: np.ndarray
    ) -> np.ndarray:
        """Rigid-body joint torques (J,) (no damping, no friction) for canonical vectors."""
        q, v, a = self.to_pin_q(joint_pos), self.to_pin_v(joint_vel), self.to_pin_v(joint_acc)
        return pin.rnea(model, data, q, v, a)[self.v_idx]

    def joint_inertia(self, model: pin.Model, data: pin.Data, joint_pos: np.ndarray) -> np.ndarray:
        """Joint-space inertia matrix (J, J) at canonical positions, armature included."""
        if self.robot.mimic_joints:
            return _mimic_crba(model, data, self.to_pin_q(joint_pos))[np.ix_(self.v_idx, self.v_idx)]
        mass = pin.crba(model, data, self.to_pin_q(joint_pos))
        mass = np.triu(mass) + np.triu(mass, 1).T  # Pinocchio fills the upper triangle only
        return mass[np.ix_(self.v_idx, self.v_idx)]


def rotation_of_wxyz(quat: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotation matrices (body to world) of (N, 4) unit quaternions, scalar first."""
    w, x, y, z = quat[:, 0], quat[:, 1], quat[:, 2], quat[:, 3]
    out = np.empty((quat.shape[0], 3, 3))
    out[:, 0, 0] = 1 - 2 * (y * y + z * z)
    out[:, 0, 1] = 2 * (x * y - w * z)
    out[:, 0, 2] = 2 * (x * z + w * y)
    out[:, 1, 0] = 2 * (x * y + w * z)
    out[:, 1, 1] = 1 - 2 * (x * x + z * z)
    out[:, 1, 2] = 2 * (y * z - w * x)
    out[:, 2, 0] = 2 * (x * z - w * y)
    out[:, 2, 1] = 2 * (y * z + w * x)
    out[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return out


class RigidBodyReference:
    """Rigid-body dynamics of ``robot`` at physical parameters ``params`` (relative to nominal),
    with the joints' viscous damping D and sliding Coulomb friction F, canonical joint order.

    Friction is the sliding law -F sign(v) throughout (set-valued at rest, where it gives 0):
    the reference answers "what torque gives this motion", not how an engine resolves sticking.
    """

    def __init__(self, robot: Robot, params: PhysicsParams | None = None):
        self.robot = robot
        self.params = ParamBatch.from_params(robot, params if params is not None else PhysicsParams(), 1)
        """The resolved parameters (one row)."""
        self.params.validate(robot)
        self.layout = PinocchioModel(robot)
        r, p = robot, self.params
        self.model = self.layout.compose(
            p.link_mass_kg(r)[0], p.link_com_m(r)[0], p.link_inertia_kgm2(r)[0], p.joint_armature(r)[0]
        )
        self.data = self.model.createData()
        self.joint_damping = self.params.joint_damping(robot)[0]
        """(J,) N·m·s/rad or N·s/m."""
        self.joint_friction = self.params.joint_friction(robot)[0]
        """(J,) Coulomb friction level, N·m or N."""

    def inverse_dynamics(self, joint_pos: np.ndarray, joint_vel: np.ndarray, joint_acc: np.ndarray) -> np.ndarray:
        """Joint torques (J,) that produce ``joint_acc`` at the state: rnea + D v + F sign(v)."""
        tau = self.layout.rnea(self.model, self.data, joint_pos, joint_vel, joint_acc)
        return tau + self.joint_damping * joint_vel + self.joint_friction * np.sign(joint_vel)

    def gravity_torque(self, joint_pos: np.ndarray) -> np.ndarray:
        """Joint torques (J,) that hold ``joint_pos`` at rest, g(q)."""
        zero = np.zeros(self.robot.n_joints)
        return self.inverse_dynamics(joint_pos, zero, zero)

    def joint_inertia(self, joint_pos: np.ndarray) -> np.ndarray:
        """Joint-space inertia matrix M(q) (J, J), armature included."""
        return self.layout.joint_inertia(self.model, self.data, joint_pos)

    def forward_dynamics(self, joint_pos: np.ndarray, joint_vel: np.ndarray, joint_torque: np.ndarray) -> np.ndarray:
        """Joint accelerations (J,) under joint torques (J,): M^-1 (tau - bias - D v - F sign(v)),
        the inverse of ``inverse_dynamics``."""
        lay = self.layout
        v = lay.to_pin_v(joint_vel)
        total = lay.to_pin_v(joint_torque) - lay.to_pin_v(self.joint_damping) * v
        if self.joint_friction.any():  # frictionless: not even a -0.0 term, the simulator's own sum
            total = total - lay.to_pin_v(self.joint_friction) * np.sign(v)
        return lay.aba(self.model, self.data, lay.to_pin_q(joint_pos), v, total)[lay.v_idx]
