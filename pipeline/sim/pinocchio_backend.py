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

from pipeline.sim.base import JointState, Simulator, wrap_to_pi
from randomization import ParamBatch
from robots import Robot, RobotError


def build_pinocchio_model(robot: Robot) -> pin.Model:
    try:
        return pin.buildModelFromXML(robot.urdf.physics_urdf)
    except (RuntimeError, ValueError) as exc:
        raise RobotError(f"{robot.name}: Pinocchio cannot load the URDF ({str(exc).splitlines()[0]})") from None


class PinocchioSimulator(Simulator):
    name = "pinocchio"

    refine: int = 1
    """Internal steps per physics step of the command semantics (the proxy integrates finer)."""

    def __init__(self, robot: Robot, num_envs: int):
        super().__init__(robot, num_envs)
        self.dt = robot.timestep_s / self.refine
        self._pd = robot.actuator_kind == "pd"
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
        nv = self.model.nv
        self._lower = np.tril_indices(nv, -1)
        self._damping_v, self._friction_v = np.zeros((num_envs, nv)), np.zeros((num_envs, nv))
        # Unactuated dofs: no gains, no torque (limit 0 clamps any command there to 0).
        self._kp_v, self._kd_v, self._limit_v = (
            np.zeros((num_envs, nv)),
            np.zeros((num_envs, nv)),
            np.zeros((num_envs, nv)),
        )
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

    # The inner loop works in Pinocchio's velocity order ("v-order", length nv): per-environment
    # gains, limits, damping and friction are laid out there by _apply_params, so a physics step
    # is a handful of vector operations and one or two aba calls.

    def _coulomb_friction(self, i: int, q: np.ndarray, v: np.ndarray, a_free: np.ndarray, dt: float):
        """Coulomb friction torque (v-order) resolved on the next step's velocity, and M^-1.

        The friction torques are those that stop each joint within this step where they can,
        bounded by the friction level: the box-constrained problem that MuJoCo's frictionloss
        constraint and PyBullet's capped velocity motor solve. While every joint slides the answer
        is -F sign(v + h a), while every one sticks it is the torque that stops them (both checked
        directly); otherwise projected Gauss-Seidel to convergence.
        At rest a joint sticks instead of chattering.
        """
        model, data = self._models[i], self._datas[i]
        bound = self._friction_bound(i, v)
        minv = pin.computeMinverse(model, data, q)
        minv[self._lower] = minv.T[self._lower]  # Pinocchio fills the upper triangle only
        v_free = v + dt * a_free
        tau = -bound * np.sign(v_free)
        v_next = v_free + dt * (minv @ tau)
        if np.all((np.sign(v_next) == np.sign(v_free)) | (bound == 0.0)):
            return tau, minv
        # Every joint with friction sticking is the other closed form: the torques that stop them.
        f = bound > 0
        stick = np.zeros_like(tau)
        stick[f] = np.linalg.solve(minv[np.ix_(f, f)], -v_free[f] / dt)
        if np.all(np.abs(stick[f]) <= bound[f]):
            return stick, minv
        tau = np.clip(stick, -bound, bound)  # a warm start for the mixed case
        for _ in range(100):
            previous = tau.copy()
            for j in np.flatnonzero(bound):
                v_j = v_free[j] + dt * (minv[j] @ tau)
                tau[j] = min(max(tau[j] - v_j / (dt * minv[j, j]), -bound[j]), bound[j])
            if np.max(np.abs(tau - previous)) <= 1e-12 * (1.0 + np.max(bound)):
                break
        return tau, minv

    def _friction_bound(self, i: int, v: np.ndarray) -> np.ndarray:
        """Friction level per dof, v-order (the proxy raises it at rest for stiction)."""
        return self._friction_v[i]

    def _actuator(self, i: int, command_v: np.ndarray, pos_v: np.ndarray, v: np.ndarray, dt: float) -> np.ndarray:
        """Joint torque (v-order) at one physics step: the law of ``base.actuator_torque``, with
        zero gains and torque on unactuated dofs."""
        raw = self._kp_v[i] * (command_v - pos_v) - self._kd_v[i] * v if self._pd else command_v
        return np.minimum(np.maximum(raw, -self._limit_v[i]), self._limit_v[i])

    def _acceleration(self, i: int, q, v, tau: np.ndarray, dt: float, implicit: bool) -> np.ndarray:
        """Acceleration (v-order) of env i under joint torque tau with damping and friction; with
        ``implicit``, damping is integrated implicitly as MuJoCo's Euler (eulerdamp) does:
        (M + h D) a = total force, obtained from aba by adding h D to the armature."""
        total = tau - self._damping_v[i] * v
        use_implicit = implicit and self._has_damping[i]
        if self._has_friction[i]:
            a_free = pin.aba(self._models[i], self._datas[i], q, v, total).copy()
            tau_f, minv = self._coulomb_friction(i, q, v, a_free, dt)
            if not use_implicit:
                return a_free + minv @ tau_f
            total = total + tau_f
        model = self._implicit[i] if use_implicit else self._models[i]
        return pin.aba(model, self._datas[i], q, v, total).copy()

    def step(self, command: np.ndarray, n_substeps: int | None = None) -> None:
        command = self._check_command(command)
        h = self.dt
        steps = (n_substeps or self.robot.decimation) * self.refine
        vi = self._v_idx
        act_v = vi[self.robot.actuated_index]
        command_v = np.zeros(self.model.nv)
        pos_v = np.zeros(self.model.nv)
        for i in range(self.num_envs):
            q, v = self._q[i], self._v[i]
            model = self._models[i]
            command_v[act_v] = command[i]
            pos_v[vi] = self._angle[i]
            for _ in range(steps):
                a = self._acceleration(i, q, v, self._actuator(i, command_v, pos_v, v, h), h, implicit=True)
                v = v + h * a
                q = pin.integrate(model, q, v * h)
                # The canonical (unwrapped) angle advances exactly as pin.integrate turns (cos, sin).
                pos_v = pos_v + h * v
            self._q[i], self._v[i], self._angle[i] = q, v, pos_v[vi]

    def state(self) -> JointState:
        return JointState(self._angle.copy(), self._v[:, self._v_idx].copy())

    def forward_dynamics(self, state: JointState, joint_torque: np.ndarray) -> np.ndarray:
        self._check_state(state, self.num_envs)
        out = np.empty_like(state.joint_pos)
        for i in range(self.num_envs):
            q = self._to_pin_q(state.joint_pos[i])
            v = self._to_pin_v(state.joint_vel[i])
            a = self._acceleration(i, q, v, self._to_pin_v(joint_torque[i]), self.dt, implicit=False)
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
            implicit.armature[self._v_idx] += self.dt * damping[k]
            self._implicit[i] = implicit
        vi, act_v = self._v_idx, self._v_idx[r.actuated_index]
        self._damping_v[np.ix_(env_ids, vi)] = damping
        self._friction_v[np.ix_(env_ids, vi)] = friction
        self._has_damping = np.any(self._damping_v > 0, axis=1)
        self._has_friction = np.any(self._friction_v > 0, axis=1)
        self._kp_v[np.ix_(env_ids, act_v)] = params.kp(r)
        self._kd_v[np.ix_(env_ids, act_v)] = params.kd(r)
        self._limit_v[np.ix_(env_ids, act_v)] = params.torque_limit(r)

    def inverse_dynamics(
        self, joint_pos: np.ndarray, joint_vel: np.ndarray, joint_acc: np.ndarray, env: int = 0
    ) -> np.ndarray:
        """Joint torques (J,) that produce joint_acc at the state, with this env's damping and
        (sliding) Coulomb friction: rnea + D v + F sign(v). Canonical order."""
        model, data = self._models[env], self._datas[env]
        q, v, a = self._to_pin_q(joint_pos), self._to_pin_v(joint_vel), self._to_pin_v(joint_acc)
        tau = pin.rnea(model, data, q, v, a)[self._v_idx]
        vi = self._v_idx
        return tau + self._damping_v[env, vi] * joint_vel + self._friction_v[env, vi] * np.sign(joint_vel)

    def joint_inertia(self, joint_pos: np.ndarray, env: int = 0) -> np.ndarray:
        """Joint-space inertia matrix (J, J) at a canonical position (armature included)."""
        model, data = self._models[env], self._datas[env]
        mass = pin.crba(model, data, self._to_pin_q(joint_pos))
        mass = np.triu(mass) + np.triu(mass, 1).T  # Pinocchio fills the upper triangle only
        return mass[np.ix_(self._v_idx, self._v_idx)]

    def engine_model(self, env: int) -> pin.Model:
        return self._models[env]
