"""PyBullet backend (DIRECT mode): N copies of the robot in one physics client.

PyBullet's defaults disagree with the URDF in ways that measure as 25-35 % acceleration error;
each is undone here and tested:
- inertia is recomputed from collision shapes unless loaded with URDF_USE_INERTIA_FROM_FILE;
- a link without <inertial> gets 1 kg (URDF says massless): set to 0 explicitly;
- changeDynamics(mass=...) recomputes the inertia: mass and localInertiaDiagonal go together;
- default velocity motors hold every joint: disabled before torque control;
- links get 0.04 linear/angular damping: zeroed; joint damping is applied by us, explicitly;
- torque control does not clamp to the URDF effort: the command is clamped like everywhere else;
- joint speeds are clamped to 100 rad/s (maxJointVelocity): lifted.
Coulomb friction is PyBullet's joint friction idiom: a velocity motor with target 0 whose force
is capped at the friction level.
Joint position limits need nothing here: loadURDF gives every revolute and prismatic joint with
lower <= upper a joint-limit constraint, which holds under torque control with the default motors
disabled (measured: 5e-3 rad past the Panda's joint 4 under a saturated 87 N·m push, 8e-3 m on the
cart-pole's slider at 20 N, corrected back by ERP within a few steps; a joint the URDF leaves
unlimited stays so, the physics URDF drops lower = upper = 0 on continuous joints).
tests/sim/test_limits.py checks it for every registered robot.
"""

from __future__ import annotations

import os
import tempfile
import xml.etree.ElementTree as ET

import numpy as np

from pipeline.sim.quiet import quiet_c_stdout

with quiet_c_stdout():  # the import prints a build banner
    import pybullet as pb
    from pybullet_utils.bullet_client import BulletClient

from pipeline.sim.base import JointState, Simulator, actuator_torque
from randomization import ParamBatch
from robots import Robot, RobotError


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
        }
    )

    def __init__(self, robot: Robot, num_envs: int):
        super().__init__(robot, num_envs)
        with quiet_c_stdout():
            self.client = BulletClient(connection_mode=pb.DIRECT)
        c = self.client
        c.setGravity(0, 0, -9.81)
        c.setTimeStep(robot.timestep_s)
        fd, path = tempfile.mkstemp(suffix=".urdf")
        try:
            with os.fdopen(fd, "w") as fh:
                fh.write(_with_colliders(robot.urdf.physics_urdf))
            flags = pb.URDF_USE_INERTIA_FROM_FILE
            with quiet_c_stdout():  # "No inertial data for link" is handled below
                self.bodies = [c.loadURDF(path, useFixedBase=True, flags=flags) for _ in range(num_envs)]
        except pb.error as exc:
            raise RobotError(f"{robot.name}: PyBullet cannot load the URDF ({exc})") from None
        finally:
            os.unlink(path)
        body = self.bodies[0]
        index = {c.getJointInfo(body, j)[1].decode(): j for j in range(c.getNumJoints(body))}
        link_index = {c.getJointInfo(body, j)[12].decode(): j for j in range(c.getNumJoints(body))}
        link_index[c.getBodyInfo(body)[0].decode()] = -1
        self._joints = [index[n] for n in robot.joint_names]
        self._act_joints = [self._joints[k] for k in robot.actuated_index]
        self._links = [link_index[n] for n in robot.link_names]
        massive = {li.name for li in robot.urdf.inertials}
        self._nominal_inertia_diag = {}
        for b in self.bodies:
            for name, li in link_index.items():
                c.changeDynamics(b, li, linearDamping=0.0, angularDamping=0.0, jointDamping=0.0)
                # PyBullet silently clamps joint speeds to 100 rad/s by default. A separate call on
                # purpose: given together with jointDamping, PyBullet drops the jointDamping (measured).
                c.changeDynamics(b, li, maxJointVelocity=1e6)
                if name not in massive:
                    c.changeDynamics(b, li, mass=0.0, localInertiaDiagonal=[0.0, 0.0, 0.0])
                # Robots of different environments overlap in space: no collisions at all.
                c.setCollisionFilterGroupMask(b, li, 0, 0)
            c.setJointMotorControlArray(b, self._joints, pb.VELOCITY_CONTROL, forces=[0.0] * len(self._joints))
        for name, li in zip(robot.link_names, self._links, strict=True):
            self._nominal_inertia_diag[name] = np.array(c.getDynamicsInfo(body, li)[2])
        self._friction = np.zeros((num_envs, robot.n_joints))
        self._damping = np.zeros((num_envs, robot.n_joints))
        self._apply_params(self.params, np.arange(num_envs))

    def reset(self, state: JointState, env_ids: np.ndarray | None = None) -> None:
        ids = self._ids(env_ids)
        self._check_state(state, len(ids))
        for k, i in enumerate(ids):
            for j, q, v in zip(self._joints, state.joint_pos[k], state.joint_vel[k], strict=True):
                self.client.resetJointState(self.bodies[i], j, q, v)

    def state(self) -> JointState:
        pos = np.empty((self.num_envs, self.robot.n_joints))
        vel = np.empty_like(pos)
        for i, b in enumerate(self.bodies):
            states = self.client.getJointStates(b, self._joints)
            pos[i] = [s[0] for s in states]
            vel[i] = [s[1] for s in states]
        return JointState(pos, vel)

    def _apply_joint_torque(self, joint_torque: np.ndarray, joint_vel: np.ndarray) -> None:
        """Raw joint torques (N, J) plus explicit viscous damping, set for the next stepSimulation."""
        total = joint_torque - self._damping * joint_vel
        for i, b in enumerate(self.bodies):
            self.client.setJointMotorControlArray(b, self._joints, pb.TORQUE_CONTROL, forces=total[i].tolist())

    def step(self, command: np.ndarray, n_substeps: int | np.ndarray | None = None) -> None:
        command = self._check_command(command)
        idx = self.robot.actuated_index
        # One physics client steps every environment's body at once.
        for _ in range(self._common_substeps(n_substeps)):
            s = self.state()
            torque = np.zeros_like(s.joint_pos)
            torque[:, idx] = actuator_torque(self.robot, self.params, command, s.joint_pos, s.joint_vel)
            self._apply_joint_torque(torque, s.joint_vel)
            self.client.stepSimulation()

    def forward_dynamics(self, state: JointState, joint_torque: np.ndarray) -> np.ndarray:
        # PyBullet has no forward-dynamics call: take one semi-implicit Euler step from the state and
        # read a = (v' - v) / h, which exercises the very path that step() uses.
        self._check_state(state, self.num_envs)
        saved = self.state()
        self.reset(state)
        self._apply_joint_torque(joint_torque, state.joint_vel)
        self.client.stepSimulation()
        after = self.state()
        self.reset(saved)
        return (after.joint_vel - state.joint_vel) / self.robot.timestep_s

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

    def engine_dynamics(self, env: int, link_name: str) -> tuple:
        """PyBullet's getDynamicsInfo for a link of one environment, for read-back in tests."""
        return self.client.getDynamicsInfo(self.bodies[env], self._links[self.robot.link_names.index(link_name)])

    def close(self) -> None:
        if self.client is not None:
            self.client.disconnect()
            self.client = None
