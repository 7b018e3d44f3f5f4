"""Pinocchio backend: forward dynamics with ``pin.aba``, configurations integrated with ``pin.integrate``.

This is the rigid-body core of the reality proxy. The per-environment models and the canonical <->
Pinocchio conversions (continuous joints are (cos, sin) pairs in q) come from
``reference.PinocchioModel``, the one model builder, shared with the parity reference. Traps
handled here:
- ``aba`` uses ``model.armature`` but not ``model.damping`` or ``model.friction``: viscous damping and
  Coulomb friction are applied here as joint torques;
- inertias are perturbed on per-environment model copies (``PinocchioModel.compose``), never in place;
- ``aba`` knows no joint limits: the URDF position limits are hard, inelastic limits resolved here,
  in the same semi-implicit step (``_limit_velocity``).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from pipeline.sim.base import JointState, Simulator
from pipeline.sim.reference import PinocchioModel, build_pinocchio_model
from randomization import ParamBatch
from robots import Robot

__all__ = ["PinocchioSimulator", "build_pinocchio_model"]


class PinocchioSimulator(Simulator):
    name = "pinocchio"

    def __init__(self, robot: Robot, num_envs: int, timestep_divisor: int = 1):
        """``timestep_divisor``: internal integration steps per physics step of the command
        semantics (robot.timestep_s); the proxy integrates finer."""
        super().__init__(robot, num_envs)
        self.refine = timestep_divisor
        """Internal steps per physics step (``timestep_divisor``)."""
        self.dt = robot.timestep_s / self.refine
        self._pd = robot.actuator_kind == "pd"
        self._layout = PinocchioModel(robot)
        self.model = self._layout.model
        m = self.model
        self._v_idx = self._layout.v_idx
        self._link_frames = self._layout.link_frames
        """Per massive link: (the joint it rides on, its placement in that joint's frame)."""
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
        lower, upper = robot.position_limits()
        self._lower_v, self._upper_v = np.full(nv, -np.inf), np.full(nv, np.inf)
        """Joint position limits (v-order, rad or m; infinite where unlimited)."""
        self._lower_v[self._v_idx], self._upper_v[self._v_idx] = lower, upper
        self._limited_v = np.isfinite(self._lower_v) | np.isfinite(self._upper_v)
        self._limit_q_idx = np.zeros(nv, dtype=np.int64)
        """Per dof: its index in q (a limited joint is never continuous: one q entry per dof)."""
        self._limit_q_idx[self._v_idx] = self._layout.q_idx
        self._angle = np.tile(np.array(robot.default_pose), (num_envs, 1))
        self._q = np.stack([self._layout.to_pin_q(self._angle[i]) for i in range(num_envs)])
        self._v = np.zeros((num_envs, m.nv))
        # This class's own mapping, not an override: a subclass applies its parameters once its
        # own attributes exist.
        PinocchioSimulator._apply_params(self, self.params, np.arange(num_envs))

    # --- interface

    def reset(self, state: JointState, env_ids: np.ndarray | None = None) -> None:
        """Set the canonical joint state of ``env_ids`` (all by default); subclasses that hold
        per-environment state of their own (the proxy's motor lag) clear it here."""
        ids = self._ids(env_ids)
        self._check_state(state, len(ids))
        for k, i in enumerate(ids):
            self._angle[i] = state.joint_pos[k]
            self._q[i] = self._layout.to_pin_q(state.joint_pos[k])
            self._v[i] = self._layout.to_pin_v(state.joint_vel[k])

    # The inner loop works in Pinocchio's velocity order ("v-order", length nv): per-environment
    # gains, limits, damping and friction are laid out there by _apply_params, so a physics step
    # is a handful of vector operations and one or two aba calls.

    def _coulomb_friction(
        self, i: int, q: np.ndarray, v: np.ndarray, a_free: np.ndarray, dt: float
    ) -> tuple[np.ndarray, np.ndarray]:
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
        """Coulomb friction level (v-order, N·m or N) of env i at v-order velocity ``v``: the bound of
        the friction torque resolved in ``_coulomb_friction`` (the proxy raises it at rest for stiction)."""
        return self._friction_v[i]

    def _actuator(self, i: int, command_v: np.ndarray, pos_v: np.ndarray, v: np.ndarray, dt: float) -> np.ndarray:
        """Joint torque (v-order) of env i at one internal step of length ``dt``, for the v-order
        command (torque or PD target), positions and velocities: the law of ``base.actuator_torque``,
        with zero gains and torque on unactuated dofs (the proxy adds speed limits and motor lag)."""
        raw = self._kp_v[i] * (command_v - pos_v) - self._kd_v[i] * v if self._pd else command_v
        return np.minimum(np.maximum(raw, -self._limit_v[i]), self._limit_v[i])

    def _acceleration(
        self, i: int, q: np.ndarray, v: np.ndarray, tau: np.ndarray, dt: float, implicit: bool
    ) -> np.ndarray:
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

    def step(self, command: np.ndarray, n_substeps: int | np.ndarray | None = None) -> None:
        command = self._check_command(command)
        h = self.dt
        substeps = self._check_substeps(n_substeps) * self.refine
        limited = bool(self._limited_v.any())
        vi = self._v_idx
        act_v = vi[self.robot.actuated_index]
        command_v = np.zeros(self.model.nv)
        pos_v = np.zeros(self.model.nv)
        for i in range(self.num_envs):
            q, v = self._q[i], self._v[i]
            model = self._models[i]
            command_v[act_v] = command[i]
            pos_v[vi] = self._angle[i]
            for _ in range(substeps[i]):
                a = self._acceleration(i, q, v, self._actuator(i, command_v, pos_v, v, h), h, implicit=True)
                v = v + h * a
                landed = None
                if limited:
                    v, landed = self._limit_velocity(i, q, pos_v, v, h)
                q = pin.integrate(model, q, v * h)
                # The canonical (unwrapped) angle advances exactly as pin.integrate turns (cos, sin).
                pos_v = pos_v + h * v
                if landed is not None:
                    q, pos_v, v = self._land(i, q, pos_v, v, landed)
            self._q[i], self._v[i], self._angle[i] = q, v, pos_v[vi]

    # --- joint limits
    #
    # A hard, inelastic limit, resolved in the semi-implicit step itself: after v' = v + h a, the
    # dofs that would pass a limit in q + h v' get the joint impulse that makes them land exactly on
    # it, and once there the impulse that leaves them no velocity into it. Both are the same small
    # problem: the velocity closest to the unconstrained one in the metric of the step's inertia
    # (M + armature + h D, the operator the step itself inverts), within per-dof bounds (Gauss's
    # principle of least constraint, as a box QP in the impulses). The impulse of one joint's limit
    # reaches the others through that inertia, as a real end stop's would.
    # Why not Pinocchio 4.1's JointLimitConstraintModel: its constraint solvers (ADMM, PGS on a
    # Delassus operator) are built for contact with compliance and warm starts; a fixed-base robot
    # here has at most 7 dofs and touches a limit on few steps, where this direct scheme is exact
    # (it lands on the limit to round-off), costs nothing on steps away from limits (one vector
    # comparison), and shares the projected Gauss-Seidel idiom of the friction solve above.

    def _limit_velocity(
        self, i: int, q: np.ndarray, pos_v: np.ndarray, v: np.ndarray, h: float
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """The next velocity (v-order) with no limited dof past its limit after q + h v, and which
        dofs the limit stopped (None when no limit is reached this step)."""
        ahead = pos_v + h * v
        # Unlimited dofs have infinite bounds: no mask needed on this path, taken at every step.
        if not ((ahead < self._lower_v) | (ahead > self._upper_v)).any():
            return v, None
        # Velocity bounds that put each limited dof at most exactly on its limit after this step.
        v_lower = np.where(self._limited_v, (self._lower_v - pos_v) / h, -np.inf)
        v_upper = np.where(self._limited_v, (self._upper_v - pos_v) / h, np.inf)
        v_next, impulse = self._project(self._step_minv(i, q), v, v_lower, v_upper)
        return v_next, impulse != 0.0

    def _land(
        self, i: int, q: np.ndarray, pos_v: np.ndarray, v: np.ndarray, landed: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """After the position update: the dofs the limit stopped sit exactly on it (round-off of
        pos + h (limit - pos) / h removed), and an inelastic impact leaves them no velocity into it."""
        at_lower = landed & (np.abs(pos_v - self._lower_v) <= np.abs(pos_v - self._upper_v))
        at_upper = landed & ~at_lower
        pos_v = np.where(at_lower, self._lower_v, np.where(at_upper, self._upper_v, pos_v))
        q = q.copy()
        q[self._limit_q_idx[landed]] = pos_v[landed]
        v_lower = np.where(at_lower, 0.0, -np.inf)
        v_upper = np.where(at_upper, 0.0, np.inf)
        if np.any(v < v_lower) or np.any(v > v_upper):
            v, _ = self._project(self._step_minv(i, q), v, v_lower, v_upper)
        return q, pos_v, v

    def _step_minv(self, i: int, q: np.ndarray) -> np.ndarray:
        """(M + armature + h D)^-1 at q, full (v-order): the step's inverse inertia, which maps a
        joint impulse to the velocity change it makes under implicit damping."""
        model = self._implicit[i] if self._has_damping[i] else self._models[i]
        minv = pin.computeMinverse(model, self._datas[i], q)
        minv[self._lower] = minv.T[self._lower]  # Pinocchio fills the upper triangle only
        return minv

    @staticmethod
    def _project(
        minv: np.ndarray, v: np.ndarray, v_lower: np.ndarray, v_upper: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The velocity v + minv p closest to ``v`` in the metric minv^-1 with v_lower <= v + minv p
        <= v_upper, and the joint impulse p (zero on dofs whose bound is not reached).

        Projected Gauss-Seidel on the impulses: each dof's impulse is the one that brings its own
        velocity into its bounds given the others'; it converges for the SPD minv. First the closed
        form for the set of dofs out of bounds now, which is the answer whenever their impulses
        push each other no further out (one joint at a limit: always).
        """
        out = (v < v_lower) | (v > v_upper)
        impulse = np.zeros_like(v)
        target = np.clip(v, v_lower, v_upper)
        impulse[out] = np.linalg.solve(minv[np.ix_(out, out)], (target - v)[out])
        v_next = v + minv @ impulse
        # A bound only pushes: up from below (p >= 0), down from above (p <= 0).
        pulls = ((v < v_lower) & (impulse < 0)) | ((v > v_upper) & (impulse > 0))
        tol = 1e-12 * (1.0 + np.max(np.abs(target)))
        if not pulls.any() and np.all((v_next >= v_lower - tol) & (v_next <= v_upper + tol)):
            return v_next, impulse
        bounded = np.flatnonzero(np.isfinite(v_lower) | np.isfinite(v_upper))
        for _ in range(200):
            previous = impulse.copy()
            for j in bounded:
                c = v[j] + minv[j] @ impulse - minv[j, j] * impulse[j]  # dof j's velocity without its own impulse
                impulse[j] = (min(max(c, v_lower[j]), v_upper[j]) - c) / minv[j, j]
            if np.max(np.abs(minv @ (impulse - previous))) <= tol:
                break
        return v + minv @ impulse, impulse

    def state(self) -> JointState:
        return JointState(self._angle.copy(), self._v[:, self._v_idx].copy())

    def forward_dynamics(self, state: JointState, joint_torque: np.ndarray) -> np.ndarray:
        self._check_state(state, self.num_envs)
        out = np.empty_like(state.joint_pos)
        for i in range(self.num_envs):
            q = self._layout.to_pin_q(state.joint_pos[i])
            v = self._layout.to_pin_v(state.joint_vel[i])
            a = self._acceleration(i, q, v, self._layout.to_pin_v(joint_torque[i]), self.dt, implicit=False)
            out[i] = a[self._v_idx]
        return out

    def _apply_params(self, params: ParamBatch, env_ids: np.ndarray) -> None:
        """Rebuild the models of ``env_ids`` from the nominal one at the resolved ``params`` (row k
        for ``env_ids[k]``) and lay out their damping, friction, gains and limits in v-order;
        never compounding. A subclass extends the models after calling this."""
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
            model = self._layout.compose(mass[k], com[k], inertia[k], armature[k])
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
        tau = self._layout.rnea(self._models[env], self._datas[env], joint_pos, joint_vel, joint_acc)
        vi = self._v_idx
        return tau + self._damping_v[env, vi] * joint_vel + self._friction_v[env, vi] * np.sign(joint_vel)

    def joint_inertia(self, joint_pos: np.ndarray, env: int = 0) -> np.ndarray:
        """Joint-space inertia matrix (J, J) at a canonical position (armature included)."""
        return self._layout.joint_inertia(self._models[env], self._datas[env], joint_pos)

    def engine_model(self, env: int) -> pin.Model:
        return self._models[env]
