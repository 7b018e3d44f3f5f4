"""Pinocchio backend: forward dynamics with ``pin.aba``, configurations integrated with ``pin.integrate``.

This is the rigid-body core of the reality proxy. Traps handled here:
- a URDF continuous joint has nq = 2 (cos, sin) and nv = 1 in Pinocchio, so canonical angles are
  converted at the boundary and unwrapped against the previous angle;
- ``aba`` uses ``model.armature`` but not ``model.damping`` or ``model.friction``: viscous damping and
  Coulomb friction are applied here as joint torques;
- inertias are perturbed on per-environment model copies, recomposed from the URDF's per-link
  inertials (Pinocchio merges fixed-jointed links into their joint's body, so a link's own
  parameters must be re-added, not scaled in the merged body).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from pipeline.sim.base import JointState, Simulator, actuator_torque, wrap_to_pi
from randomization import ParamBatch
from robots import Robot, RobotError


def build_pinocchio_model(robot: Robot) -> pin.Model:
    try:
        return pin.buildModelFromXML(robot.urdf.physics_urdf)
    except (RuntimeError, ValueError) as exc:
        raise RobotError(f"{robot.name}: Pinocchio cannot load the URDF ({str(exc).splitlines()[0]})") from None


class PinocchioSimulator(Simulator):
    name = "pinocchio"

    def __init__(self, robot: Robot, num_envs: int):
        super().__init__(robot, num_envs)
        self.model = build_pinocchio_model(robot)
        m = self.model
        ids = [m.getJointId(n) for n in robot.joint_names]
        self._q_idx = np.array([m.idx_qs[i] for i in ids])
        self._v_idx = np.array([m.idx_vs[i] for i in ids])
        self._continuous = np.array([m.nqs[i] == 2 for i in ids])
        self._joint_ids = ids
        # Each massive moving link: the joint it rides on and its placement in that joint's frame.
        self._link_frames = []
        for name in robot.link_names:
            frame = m.frames[m.getFrameId(name, pin.FrameType.BODY)]
            self._link_frames.append((frame.parentJoint, frame.placement))
        self._models = [m.copy() for _ in range(num_envs)]
        self._implicit = [m.copy() for _ in range(num_envs)]
        """Per env: the model with armature + h * damping, for the implicit-damping solve."""
        self._datas = [mdl.createData() for mdl in self._models]
        self._damping = self.params.joint_damping(robot)
        self._friction = self.params.joint_friction(robot)
        self._angle = np.tile(np.array(robot.default_pose), (num_envs, 1))
        self._q = np.stack([self._to_pin_q(self._angle[i]) for i in range(num_envs)])
        self._v = np.zeros((num_envs, m.nv))
        self._apply_params(self.params, np.arange(num_envs))

    # --- canonical <-> Pinocchio configuration

    def _to_pin_q(self, joint_pos: np.ndarray) -> np.ndarray:
        q = pin.neutral(self.model)
        for k, (iq, cont) in enumerate(zip(self._q_idx, self._continuous, strict=True)):
            if cont:
                q[iq], q[iq + 1] = np.cos(joint_pos[k]), np.sin(joint_pos[k])
            else:
                q[iq] = joint_pos[k]
        return q

    def _from_pin_q(self, q: np.ndarray, previous: np.ndarray) -> np.ndarray:
        out = q[self._q_idx].copy()
        c = self._continuous
        if c.any():
            angle = np.arctan2(q[self._q_idx[c] + 1], q[self._q_idx[c]])
            out[c] = previous[c] + wrap_to_pi(angle - previous[c])
        return out

    def _to_pin_v(self, joint_vel: np.ndarray) -> np.ndarray:
        v = np.zeros(self.model.nv)
        v[self._v_idx] = joint_vel
        return v

    # --- interface

    def reset(self, state: JointState, env_ids: np.ndarray | None = None) -> None:
        ids = self._ids(env_ids)
        self._check_state(state, len(ids))
        for k, i in enumerate(ids):
            self._angle[i] = state.joint_pos[k]
            self._q[i] = self._to_pin_q(state.joint_pos[k])
            self._v[i] = self._to_pin_v(state.joint_vel[k])

    def _explicit_acceleration(self, i: int, q: np.ndarray, v: np.ndarray, tau: np.ndarray, dt: float):
        """Continuous-time acceleration of env i under joint torque tau (nv), with damping and
        friction, and the total joint force that produced it."""
        model, data = self._models[i], self._datas[i]
        total = tau.copy()
        total[self._v_idx] -= self._damping[i] * v[self._v_idx]
        a = pin.aba(model, data, q, v, total).copy()
        friction = self._friction[i]
        if np.any(friction > 0):
            tau_f = self._coulomb_friction(model, data, q, v, a, friction, dt)
            a += self._minv @ tau_f
            total += tau_f
        return a, total

    def _coulomb_friction(self, model, data, q, v, a_free, friction, dt) -> np.ndarray:
        """Coulomb friction torque (nv), resolved on the next step's velocity (keeps M^-1 in self._minv).

        The friction torques are those that stop each joint within this step where they can,
        bounded by the friction level: the box-constrained problem that MuJoCo's frictionloss
        constraint and PyBullet's capped velocity motor solve, here by projected Gauss-Seidel to
        convergence. While sliding this is exactly -F sign(v + h a); at rest it sticks instead of
        chattering.
        """
        minv = pin.computeMinverse(model, data, q)
        minv = np.triu(minv) + np.triu(minv, 1).T  # Pinocchio fills the upper triangle only
        vi = self._v_idx
        w = minv[np.ix_(vi, vi)]
        v_free = v[vi] + dt * a_free[vi]
        tau = np.zeros(len(vi))
        for _ in range(100):
            previous = tau.copy()
            for j in range(len(vi)):
                if friction[j] == 0.0:
                    continue
                v_next = v_free[j] + dt * (w[j] @ tau)
                tau[j] = np.clip(tau[j] - v_next / (dt * w[j, j]), -friction[j], friction[j])
            if np.max(np.abs(tau - previous)) <= 1e-12 * (1.0 + np.max(friction)):
                break
        self._minv = minv
        out = np.zeros(model.nv)
        out[vi] = tau
        return out

    def step(self, command: np.ndarray, n_substeps: int | None = None) -> None:
        command = self._check_command(command)
        h = self.robot.timestep_s
        act_v = self._v_idx[self.robot.actuated_index]
        for i in range(self.num_envs):
            q, v = self._q[i], self._v[i]
            for _ in range(n_substeps or self.robot.decimation):
                pos = self._from_pin_q(q, self._angle[i])
                self._angle[i] = pos
                torque = actuator_torque(
                    self.robot,
                    self.params.take([i]),
                    command[i : i + 1],
                    pos[None],
                    v[self._v_idx][None],
                )[0]
                tau = np.zeros(self.model.nv)
                tau[act_v] = torque
                a, total = self._explicit_acceleration(i, q, v, tau, h)
                if np.any(self._damping[i] > 0):
                    # Joint damping implicit, as MuJoCo's Euler integrator (eulerdamp) does it:
                    # (M + h D) a = total force, where the explicit step solves M a = total force.
                    # Adding h D to the armature gives exactly that matrix to aba.
                    a = pin.aba(self._implicit[i], self._datas[i], q, v, total)
                v = v + h * a
                q = pin.integrate(self._models[i], q, v * h)
            self._q[i], self._v[i] = q, v
            self._angle[i] = self._from_pin_q(q, self._angle[i])

    def state(self) -> JointState:
        return JointState(self._angle.copy(), self._v[:, self._v_idx].copy())

    def forward_dynamics(self, state: JointState, joint_torque: np.ndarray) -> np.ndarray:
        self._check_state(state, self.num_envs)
        out = np.empty_like(state.joint_pos)
        for i in range(self.num_envs):
            q = self._to_pin_q(state.joint_pos[i])
            v = self._to_pin_v(state.joint_vel[i])
            a, _ = self._explicit_acceleration(i, q, v, self._to_pin_v(joint_torque[i]), self.robot.timestep_s)
            out[i] = a[self._v_idx]
        return out

    def _apply_params(self, params: ParamBatch, env_ids: np.ndarray) -> None:
        r = self.robot
        mass, com, inertia = (
            params.link_mass_kg(r),
            params.link_com_m(r),
            params.link_inertia_kgm2(r),
        )
        damping, friction, armature = (
            params.joint_damping(r),
            params.joint_friction(r),
            params.joint_armature(r),
        )
        for k, i in enumerate(env_ids):
            model = self.model.copy()
            composed = {jid: pin.Inertia.Zero() for jid, _ in self._link_frames}
            for li, (jid, placement) in enumerate(self._link_frames):
                composed[jid] = composed[jid] + placement.act(pin.Inertia(mass[k, li], com[k, li], inertia[k, li]))
            for jid, value in composed.items():
                model.inertias[jid] = value
            model.armature[self._v_idx] = armature[k]
            self._models[i] = model
            self._datas[i] = model.createData()
            implicit = model.copy()
            implicit.armature[self._v_idx] += self.robot.timestep_s * damping[k]
            self._implicit[i] = implicit
            self._damping[i] = damping[k]
            self._friction[i] = friction[k]

    def inverse_dynamics(
        self, joint_pos: np.ndarray, joint_vel: np.ndarray, joint_acc: np.ndarray, env: int = 0
    ) -> np.ndarray:
        """Joint torques (J,) that produce joint_acc at the state, with this env's damping and
        (sliding) Coulomb friction: rnea + D v + F sign(v). Canonical order."""
        model, data = self._models[env], self._datas[env]
        q, v, a = self._to_pin_q(joint_pos), self._to_pin_v(joint_vel), self._to_pin_v(joint_acc)
        tau = pin.rnea(model, data, q, v, a)[self._v_idx]
        return tau + self._damping[env] * joint_vel + self._friction[env] * np.sign(joint_vel)

    def joint_inertia(self, joint_pos: np.ndarray, env: int = 0) -> np.ndarray:
        """Joint-space inertia matrix (J, J) at a canonical position (armature included)."""
        model, data = self._models[env], self._datas[env]
        mass = pin.crba(model, data, self._to_pin_q(joint_pos))
        mass = np.triu(mass) + np.triu(mass, 1).T  # Pinocchio fills the upper triangle only
        return mass[np.ix_(self._v_idx, self._v_idx)]

    def engine_model(self, env: int) -> pin.Model:
        return self._models[env]
