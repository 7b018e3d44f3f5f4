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

Floating-base robots (``robot.floating_base``) take their own step (``_step_floating``), batched over
the environments; fixed-base robots never enter it. One physics step of length h:
1. tau: the actuator law at this step's state (PD explicit, as for fixed-base robots);
2. v_free = v + h W (tau - D v - b(q, v) + pushes), W = (M + armature + h D)^-1 from
   ``computeMinverse`` on the implicit-damping model: joint damping implicit (MuJoCo's eulerdamp),
   the scheme of the fixed-base step;
3. one constraint solve (``contact.FloatingBaseConstraints``) for the impulses of everything that
   acts within the step -- the feet against the ground (rigid Coulomb cones, per-foot mu), the
   joints' Coulomb friction (boxes of F h) and their position limits (rigid, inelastic) -- and
   v_next = v_free + W J^T lambda. Why one problem and not the fixed-base sequence (friction on the
   free velocity, then limits, then contacts): a standing or walking robot's joint velocities are set
   by its feet, so friction resolved on the free (falling) velocity would oppose a motion that the
   contacts then remove, and could do positive work; a contact impulse could also push a joint
   through a limit already resolved. Solved together, a joint sticks exactly when friction can hold
   it against everything else in the step, contacts included, and no impulse passes a limit. The
   same operator W, with h D in it, maps every impulse to its velocity change, so implicit damping
   acts on the contact and friction impulses too, as it does in MuJoCo's step;
4. q = integrate(q, h v_next) (SE3 exponential for the free flyer); joints that landed on a limit
   are snapped onto it (the solve's round-off), and a joint resting on a limit keeps no velocity
   into it below the solver tolerance.
A solve that does not converge is still applied (its impulses are the solver's last iterate) and
counted in ``unconverged_steps`` per environment, so that the caller can end that episode as
diverged; non-finite states skip the solve and count too. Nothing raises inside the step loop.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin

from pipeline.sim.base import (
    BASE_DOFS,
    FootContacts,
    JointState,
    Simulator,
    UnsupportedParamError,
    gravity_in_plane,
)
from pipeline.sim.contact import FloatingBaseConstraints
from pipeline.sim.reference import PinocchioModel, build_pinocchio_model, rotation_of_wxyz
from pipeline.sim.terrain import TileGround
from randomization import ParamBatch
from robots import Robot, RobotError

__all__ = ["PinocchioSimulator", "build_pinocchio_model"]

SNAP_TOLERANCE = 1e-9
"""rad or m: a dof whose limit acted and that ends this close to it is put exactly on it."""
DEFAULT_LIMIT_SPEED = 10.0
"""rad/s or m/s: the speed that sizes a joint limit's reach per step (``FloatingBaseConstraints``)
where the URDF gives no velocity limit."""
VECTOR_SPACE_JOINTS = frozenset(
    f"JointModel{kind}" for kind in ("RX", "RY", "RZ", "PX", "PY", "PZ", "RevoluteUnaligned", "PrismaticUnaligned")
)
"""Pinocchio joints whose configuration space is a vector space (integrate: q + v)."""
FRICTION_SWEEPS = 100
"""Most projected Gauss-Seidel sweeps of the mixed stick/slip friction solve."""


def coulomb_friction_torque(minv: np.ndarray, v_free: np.ndarray, bound: np.ndarray, dt: float) -> np.ndarray:
    """Coulomb friction torques (m, nv) of m environments at once, resolved on the next step's velocity.

    ``minv`` (m, nv, nv): the full, symmetric M^-1 of each (C order, as ``computeMinverse`` returns
    it); ``v_free`` (m, nv): the velocity the step reaches without friction; ``bound`` (m, nv): the
    friction level of each dof (0: none). The friction torques are those that stop each joint within
    this step where they can, bounded by the friction level: the box-constrained problem that
    MuJoCo's frictionloss constraint and PyBullet's capped velocity motor solve. While every joint
    slides the answer is -F sign(v + h a), while every one sticks it is the torque that stops them
    (both checked directly); otherwise projected Gauss-Seidel to convergence, from the sticking
    torques clipped to the bounds. At rest a joint sticks instead of chattering.

    Batched over environments, yet each environment's result is bit for bit what it would be alone:
    only elementwise operations mix the batch, and every product with M^-1 is the same BLAS call,
    item by item, that one environment makes (``np.matmul`` on stacks of C-ordered matrices: gemv
    for M^-1 tau, dot for a row of M^-1 with tau; ``np.linalg.solve``: one gesv per item). Gauss-Seidel
    runs the same sweeps per environment, each stopping at its own convergence; two or three
    environments are swept one at a time, which takes fewer numpy calls. A plain sum or einsum in
    place of those products changes bits: OpenBLAS's dot fuses its multiply-adds (FMA).
    tests/sim/test_proxy_speed_equivalence.py holds the one-environment reference.
    """
    direction = np.sign(v_free)
    tau = -bound * direction
    v_next = v_free + dt * np.matmul(minv, tau[:, :, None])[:, :, 0]
    frictional = bound > 0.0  # bounds are >= 0: the complement is bound == 0
    everywhere = frictional.all()
    slide = np.sign(v_next) == direction
    if not everywhere:
        slide |= ~frictional
    if slide.all():
        return tau
    slide = slide.all(axis=1)
    rest = np.flatnonzero(~slide) if slide.any() else None
    """The environments not all sliding (None: all)."""
    if everywhere:
        groups = [(rest, None)]
    else:
        if rest is not None:
            frictional = frictional[rest]
        if (frictional == frictional[0]).all():
            groups = [(rest, np.flatnonzero(frictional[0]))]
        else:  # dofs without friction differ between environments: one batch per pattern
            rest = np.arange(len(tau)) if rest is None else rest
            patterns, which = np.unique(frictional, axis=0, return_inverse=True)
            groups = [(rest[which.reshape(-1) == g], np.flatnonzero(f)) for g, f in enumerate(patterns)]
    for rows, dofs in groups:
        m, v, b = (minv, v_free, bound) if rows is None else (minv[rows], v_free[rows], bound[rows])
        # Every joint with friction sticking is the other closed form: the torques that stop them.
        if dofs is None:  # every dof has friction
            stick = np.linalg.solve(m, (-v / dt)[:, :, None])[:, :, 0]
            holds = (np.abs(stick) <= b).all(axis=1)
            dofs = np.arange(tau.shape[1])
        else:
            stuck = np.linalg.solve(m[:, dofs][:, :, dofs], (-v[:, dofs] / dt)[:, :, None])[:, :, 0]
            stick = np.zeros_like(b)
            stick[:, dofs] = stuck
            holds = (np.abs(stuck) <= b[:, dofs]).all(axis=1)
        if holds.all():
            solved = stick
        else:
            # The mixed case, warm-started from the sticking torques clipped to the bounds. The
            # group's environments that stick go through it too (one batch), their result discarded.
            # With every bound > 0, min(max(.)) is np.clip(stick, -b, b) bit for bit, in fewer calls.
            start = np.minimum(np.maximum(stick, -b), b) if everywhere else np.clip(stick, -b, b)
            solved = _friction_gauss_seidel(m, v, b, start, dofs, dt, holds)
            if holds.any():
                solved[holds] = stick[holds]
        if rows is None:
            return solved
        tau[rows] = solved
    return tau


def _friction_gauss_seidel(
    minv: np.ndarray,
    v_free: np.ndarray,
    bound: np.ndarray,
    tau: np.ndarray,
    dofs: np.ndarray,
    dt: float,
    skip: np.ndarray,
) -> np.ndarray:
    """Projected Gauss-Seidel on the friction torques of the mixed stick/slip case, m environments
    at once from the warm start ``tau`` (m, nv, modified): each sweep sets dof j's torque (j in
    ``dofs``, in order) to the one that stops it given the others', within its bound; an environment
    stops once a sweep moves no torque by more than 1e-12 (1 + its largest bound), at most
    ``FRICTION_SWEEPS`` sweeps. ``skip`` (m,): environments whose result is not wanted (computed
    anyway while batched).

    A sweep of the batch costs ~9 numpy calls per dof whatever its size, one environment's sweep ~1
    per dof: a few environments (at the start, or left unconverged) are swept one at a time."""
    tol = 1e-12 * (1.0 + bound.max(axis=1))
    dof_list = dofs.tolist()

    def few(count: int) -> bool:
        return count * (len(dof_list) + 3) <= 4 * len(dof_list) + 3

    wanted = np.flatnonzero(~skip).tolist()
    if few(len(wanted)):
        for k in wanted:
            _gauss_seidel_one(tau[k], minv[k], v_free[k], bound[k], tol[k], dof_list, dt, FRICTION_SWEEPS)
        return tau
    out = tau
    left = None
    """Positions in ``out`` still iterating (None: all)."""
    # Per dof j: row j of every M^-1 as a stack of (1, nv) matrices (so that row @ tau is one dot
    # per environment, the 1-D row @ tau of one environment), its velocity without friction,
    # h M^-1_jj and its bounds.
    diagonal, lower = dt * np.diagonal(minv, axis1=1, axis2=2), -bound
    terms = [(j, minv[:, j, None, :], v_free[:, j], diagonal[:, j], lower[:, j], bound[:, j]) for j in dof_list]
    tol_column = tol[:, None]
    for sweep in range(1, FRICTION_SWEEPS + 1):
        previous = tau.copy()
        column = tau[:, :, None]
        for j, row, v_j, d, lo, hi in terms:
            tau[:, j] = np.minimum(np.maximum(tau[:, j] - (v_j + dt * np.matmul(row, column)[:, 0, 0]) / d, lo), hi)
        # max |change| <= tol, elementwise (the same test, NaN included: it never passes).
        within = np.abs(tau - previous) <= tol_column
        if within.all():
            break
        done = within.all(axis=1)
        if done.any():
            keep = np.flatnonzero(~done)
            if left is None:  # tau is out: the finished rows are in place
                left = keep
            else:
                out[left] = tau
                left = left[keep]
            tau, tol_column = tau[keep], tol_column[keep]
            terms = [(t[0], *(x[keep] for x in t[1:])) for t in terms]
            if few(len(keep)):
                for t, k in zip(tau, left.tolist(), strict=True):
                    _gauss_seidel_one(t, minv[k], v_free[k], bound[k], tol[k], dof_list, dt, FRICTION_SWEEPS - sweep)
                break
    if left is None:
        return tau
    out[left] = tau
    return out


def _gauss_seidel_one(
    tau: np.ndarray,
    minv: np.ndarray,
    v_free: np.ndarray,
    bound: np.ndarray,
    tol: float,
    dofs: list[int],
    dt: float,
    sweeps: int,
) -> None:
    """``_friction_gauss_seidel`` for one environment, in place on ``tau``, for at most ``sweeps``."""
    terms = [(j, minv[j], float(v_free[j]), dt * float(minv[j, j]), -float(bound[j]), float(bound[j])) for j in dofs]
    for _ in range(sweeps):
        previous = tau.copy()
        for j, row, v_j, d, lo, hi in terms:
            tau[j] = min(max(tau[j] - (v_j + dt * (row @ tau)) / d, lo), hi)
        if np.max(np.abs(tau - previous)) <= tol:
            return


class PinocchioSimulator(Simulator):
    name = "pinocchio"

    def __init__(
        self,
        robot: Robot,
        num_envs: int,
        timestep_divisor: int = 1,
        *,
        contact_solver: str = "auto",
        contact_max_iterations: int = 1000,
        foot_radius_error_m: float = 0.0,
        contact_compliance_m_per_n: float = 0.0,
    ):
        """``timestep_divisor``: internal integration steps per physics step of the command
        semantics (robot.timestep_s); the proxy integrates finer. Floating-base robots only: the
        constraint solver (``contact.FloatingBaseConstraints``: "auto", "pgs" or "admm") and its
        iteration budget, and the proxy's contact terms (every foot sphere's radius + error; a normal
        compliance, m/N). Fixed-base robots ignore them."""
        super().__init__(robot, num_envs)
        self._contact_options = {
            "solver": contact_solver,
            "max_iterations": contact_max_iterations,
            "normal_compliance_m_per_n": contact_compliance_m_per_n,
        }
        self._foot_radius_error_m = float(foot_radius_error_m)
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
        flat = np.arange(nv * nv).reshape(nv, nv)
        self._minv_lower, self._minv_upper = flat[self._lower], flat.T[self._lower]
        """Flat indices of the strict lower triangle and of their mirrors (batched symmetrising)."""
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
        self._limited = bool(self._limited_v.any())
        self._limit_q_idx = np.zeros(nv, dtype=np.int64)
        """Per dof: its index in q (a limited joint is never continuous: one q entry per dof)."""
        self._limit_q_idx[self._v_idx] = self._layout.q_idx
        self._vector_space = m.nq == m.nv and all(j.shortname() in VECTOR_SPACE_JOINTS for j in m.joints[1:])
        """Every joint a revolute or prismatic one with bounds: pin.integrate is q + dq (the
        fixed-base step integrates all environments in one addition)."""
        self._angle = np.tile(np.array(robot.default_pose), (num_envs, 1))
        self._q = np.stack([self._layout.to_pin_q(self._angle[i]) for i in range(num_envs)])
        self._v = np.zeros((num_envs, m.nv))
        self._link_forces: np.ndarray | None = None
        """(N, L, 3) world forces held at the links' COMs (``apply_link_forces``); None: none."""
        self._com_in_joint = np.zeros((num_envs, len(robot.link_names), 3))
        """Per env and link: its (perturbed) COM in the frame of the joint it rides on, m."""
        if robot.floating_base:
            self._init_floating_base()
        # This class's own mapping, not an override: a subclass applies its parameters once its
        # own attributes exist.
        PinocchioSimulator._apply_params(self, self.params, np.arange(num_envs))

    def _init_floating_base(self) -> None:
        """State and constraint problem of a floating base (feet, ground, its gravity)."""
        r, n, lay = self.robot, self.num_envs, self._layout
        self._q[:, 2] = lay.stand_height_m()  # before the first reset: upright, feet on the ground
        self._gravity = np.tile(self.model.gravity.linear, (n, 1))
        """Per env: gravity in the ground plane's frame (``set_ground_slope``), m/s^2."""
        self._mu = np.full((n, len(r.feet)), r.ground_friction)
        """Per env and foot: the Coulomb coefficient against the ground."""
        velocity = np.array([j.velocity_limit for j in r.joints], dtype=float)
        speed = np.full(self.model.nv, DEFAULT_LIMIT_SPEED)
        speed[self._v_idx] = np.where(velocity > 0, np.maximum(velocity, DEFAULT_LIMIT_SPEED), DEFAULT_LIMIT_SPEED)
        radius = lay.foot_radius_m + self._foot_radius_error_m
        if np.any(radius <= 0):
            raise RobotError(f"{r.name}: a foot radius error of {self._foot_radius_error_m} m leaves no foot sphere")
        self.constraints = FloatingBaseConstraints(
            self.model,
            lay.foot_frames,
            radius,
            self._v_idx,
            self._lower_v,
            self._upper_v,
            speed,
            self.dt,
            n,
            reference_q=self._q[0].copy(),  # the stand pose: upright, feet on the ground
            **self._contact_options,
        )
        """The step's constraint problem (contacts, joint friction, joint limits) and its solver."""
        self._foot_force = np.zeros((n, len(r.feet)))
        self.unconverged_steps = np.zeros(n, dtype=np.int64)
        """Per env: physics steps since its last reset whose constraint solve did not converge (or whose
        state was no longer finite). Non-zero: that episode's physics is not to be trusted."""
        self.solver_iterations = np.zeros(n, dtype=np.int64)
        """Per env: the constraint solver's iterations at the last physics step."""

    # --- interface

    def reset(self, state: JointState, env_ids: np.ndarray | None = None) -> None:
        """Set the canonical joint state of ``env_ids`` (all by default); subclasses that hold
        per-environment state of their own (the proxy's motor lag) clear it here. Held link forces of
        ``env_ids`` are cleared; a floating base also forgets its warm start, contacts and its count
        of unconverged steps."""
        ids = self._ids(env_ids)
        self._check_state(state, len(ids))
        if state.base is not None:
            base_q, base_v = self._layout.base_to_pin(state.base)
        for k, i in enumerate(ids):
            self._angle[i] = state.joint_pos[k]
            if state.base is None:
                self._q[i] = self._layout.to_pin_q(state.joint_pos[k])
                self._v[i] = self._layout.to_pin_v(state.joint_vel[k])
            else:
                self._q[i] = self._layout.to_pin_q(state.joint_pos[k], base_q[k])
                self._v[i] = self._layout.to_pin_v(state.joint_vel[k], base_v[k])
        if self._link_forces is not None:
            self._link_forces[ids] = 0.0
            if not self._link_forces.any():
                self._link_forces = None
        if self.robot.floating_base:
            self.constraints.reset(ids)
            self._foot_force[ids] = 0.0
            self.unconverged_steps[ids] = 0
            self.solver_iterations[ids] = 0

    # The inner loop works in Pinocchio's velocity order ("v-order", length nv): per-environment
    # gains, limits, damping and friction are laid out there by _apply_params, so a physics step
    # is a handful of vector operations and one or two aba calls.

    def _coulomb_friction(
        self, i: int, q: np.ndarray, v: np.ndarray, a_free: np.ndarray, dt: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Coulomb friction torque (v-order) of env i resolved on the next step's velocity
        (``coulomb_friction_torque``), and M^-1. One environment: ``forward_dynamics``; the step
        solves every environment's friction in one batch."""
        minv = self._layout.minverse(self._models[i], self._datas[i], q)
        minv[self._lower] = minv.T[self._lower]  # Pinocchio fills the upper triangle only
        v_free = v + dt * a_free
        tau = coulomb_friction_torque(minv[None], v_free[None], self._friction_bound(i, v)[None], dt)
        return tau[0], minv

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
        self, i: int, q: np.ndarray, v: np.ndarray, tau: np.ndarray, dt: float, implicit: bool, fext=None
    ) -> np.ndarray:
        """Acceleration (v-order) of env i under joint torque tau with damping and friction; with
        ``implicit``, damping is integrated implicitly as MuJoCo's Euler (eulerdamp) does:
        (M + h D) a = total force, obtained from aba by adding h D to the armature. ``fext``: external
        forces per joint (``_external_forces``), or None."""
        total = tau - self._damping_v[i] * v
        use_implicit = implicit and self._has_damping[i]
        extra = () if fext is None else (fext,)
        if self._has_friction[i]:
            a_free = self._layout.aba(self._models[i], self._datas[i], q, v, total, *extra).copy()
            tau_f, minv = self._coulomb_friction(i, q, v, a_free, dt)
            if not use_implicit:
                return a_free + minv @ tau_f
            total = total + tau_f
        model = self._implicit[i] if use_implicit else self._models[i]
        return self._layout.aba(model, self._datas[i], q, v, total, *extra).copy()

    def _external_forces(self, i: int, data: pin.Data) -> pin.StdVec_Force:
        """Env i's held link forces as Pinocchio external forces, one per joint in its own frame
        (what aba and rnea take as ``fext``), from the joint placements in ``data.oMi`` (current)."""
        fext = pin.StdVec_Force()
        for _ in range(self.model.njoints):
            fext.append(pin.Force.Zero())
        for link in np.flatnonzero(np.any(self._link_forces[i] != 0.0, axis=1)):
            joint = self._link_frames[link][0]
            local = data.oMi[joint].rotation.T @ self._link_forces[i, link]
            # A force at the link's COM: in the joint frame, the force and its moment about the origin.
            fext[joint] = fext[joint] + pin.Force(local, np.cross(self._com_in_joint[i, link], local))
        return fext

    def step(self, command: np.ndarray, n_substeps: int | np.ndarray | None = None) -> None:
        command = self._check_command(command)
        substeps = self._check_substeps(n_substeps) * self.refine
        if self.robot.floating_base:
            self._step_floating(command, substeps)
            return
        self._step_fixed(command, substeps)

    # --- the fixed-base step
    #
    # One physics step of length h per environment: tau from the actuator law at this step's state;
    # a_free = aba(q, v, tau - D v); the Coulomb friction torque resolved on v + h a_free
    # (``coulomb_friction_torque``, with M^-1 from ``computeMinverse``); a = aba on the
    # implicit-damping model with the friction torque added (or a_free + M^-1 tau_f without
    # damping); v += h a; the joint limits (``_limit_velocity``); q = integrate(q, h v).
    # The environments are stepped together, one physics step at a time: the Pinocchio calls go
    # environment by environment (each on its own model and data, in the order above), everything
    # else is one batched operation whose every element is computed exactly as for that environment
    # alone, so each environment's trajectory is bit for bit that of stepping it by itself
    # (tests/sim/test_proxy_speed_equivalence.py).

    def _step_fixed(self, command: np.ndarray, substeps: np.ndarray) -> None:
        n, nv, vi = self.num_envs, self.model.nv, self._v_idx
        command_v = np.zeros((n, nv))
        command_v[:, vi[self.robot.actuated_index]] = command
        pos_v = np.zeros((n, nv))
        pos_v[:, vi] = self._angle
        q, v = self._q, self._v
        forces = self._link_forces
        pushed = set() if forces is None else set(np.flatnonzero(forces.reshape(n, -1).any(axis=1)).tolist())
        everyone = np.arange(n)
        plan = self._fixed_plan(everyone)
        for k in range(int(substeps.max())):
            if substeps.min() > k:
                q, v, pos_v = self._physics_step_fixed(plan, slice(None), q, v, pos_v, command_v, pushed)
            else:
                ids = np.flatnonzero(substeps > k)
                q[ids], v[ids], pos_v[ids] = self._physics_step_fixed(
                    self._fixed_plan(ids), ids, q[ids], v[ids], pos_v[ids], command_v[ids], pushed
                )
        self._q[:], self._v[:], self._angle[:] = q, v, pos_v[:, vi]

    def _fixed_plan(self, ids: np.ndarray) -> dict:
        """Who takes which Pinocchio calls in a physics step of fixed-base envs ``ids`` (positions k
        in ``ids``): "ids", "id_list"; "friction": the positions with joint friction (None: all),
        whose first aba and M^-1 are on "first" (model, data) pairs; "second": the (position, model,
        data) of the second aba (the implicit-damping model where the env has damping), which
        friction without damping skips ("explicit": those positions, None: none); "models": the
        model of every position (pin.integrate)."""
        models, datas, implicit = self._models, self._datas, self._implicit
        id_list = ids.tolist()
        friction, damping = self._has_friction[ids], self._has_damping[ids]
        fk = None if friction.all() else np.flatnonzero(friction)
        fk_list = list(range(len(id_list))) if fk is None else fk.tolist()
        explicit = friction & ~damping
        second = [
            (k, implicit[i] if damping[k] else models[i], datas[i]) for k, i in enumerate(id_list) if not explicit[k]
        ]
        return {
            "ids": ids,
            "id_list": id_list,
            "friction": fk,
            "friction_list": fk_list,
            "first": [(models[id_list[k]], datas[id_list[k]]) for k in fk_list],
            "explicit": np.flatnonzero(explicit) if explicit.any() else None,
            "explicit_in_friction": explicit[fk_list] if explicit.any() else None,
            "second": second,
            "models": [models[i] for i in id_list],
        }

    def _physics_step_fixed(
        self,
        plan: dict,
        rows,
        q: np.ndarray,
        v: np.ndarray,
        pos_v: np.ndarray,
        command_v: np.ndarray,
        pushed: set[int],
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One physics step of the fixed-base envs of ``plan`` (``_fixed_plan``; ``rows``: its ids as
        an index, a slice when all) from their q, v and canonical positions in v-order (``pos_v``);
        returns the next ones (new arrays). ``pushed``: the envs with held link forces."""
        h, ids, id_list = self.dt, plan["ids"], plan["id_list"]
        total = self._actuator(rows, command_v, pos_v, v, h) - self._damping_v[rows] * v
        aba = self._layout.aba  # pin.aba, or reference.mimic_aba on a robot with mimic joints
        extra = {}
        """Per position in ``ids`` of a pushed env: its external forces (aba's trailing argument)."""
        if pushed:
            models, datas = self._models, self._datas
            for k, i in enumerate(id_list):
                if i in pushed:
                    pin.forwardKinematics(models[i], datas[i], q[k])
                    extra[k] = (self._external_forces(i, datas[i]),)
        fk, fk_list = plan["friction"], plan["friction_list"]
        if fk_list:
            minverse = self._layout.minverse
            a_free, minv = [], []
            if extra:
                for k, (model, data) in zip(fk_list, plan["first"], strict=True):
                    a_free.append(aba(model, data, q[k], v[k], total[k], *extra.get(k, ())))
                    minv.append(minverse(model, data, q[k]))
            elif fk is None:
                for (model, data), qk, vk, tk in zip(plan["first"], q, v, total, strict=True):
                    a_free.append(aba(model, data, qk, vk, tk))
                    minv.append(minverse(model, data, qk))
            else:
                for k, (model, data) in zip(fk_list, plan["first"], strict=True):
                    a_free.append(aba(model, data, q[k], v[k], total[k]))
                    minv.append(minverse(model, data, q[k]))
            a_free, minv = np.array(a_free), np.array(minv)
            # Pinocchio fills the upper triangle only.
            if minv.shape[1] == 2:
                minv[:, 1, 0] = minv[:, 0, 1]
            else:
                flat = minv.reshape(len(a_free), -1)
                flat[:, self._minv_lower] = flat[:, self._minv_upper]
            if fk is None:
                tau_f = coulomb_friction_torque(minv, v + h * a_free, self._friction_bound(rows, v), h)
                total = total + tau_f
            else:
                tau_f = coulomb_friction_torque(minv, v[fk] + h * a_free, self._friction_bound(ids[fk], v[fk]), h)
                total[fk] = total[fk] + tau_f
        explicit = plan["explicit"]
        if explicit is None and not extra:
            a = np.array(
                [
                    aba(model, data, qk, vk, tk)
                    for (_, model, data), qk, vk, tk in zip(plan["second"], q, v, total, strict=True)
                ]
            )
        else:
            a = np.empty_like(v)
            if explicit is not None:
                # Friction without damping: a = a_free + M^-1 tau_f, no second aba.
                on = plan["explicit_in_friction"]
                a[explicit] = a_free[on] + np.matmul(minv[on], tau_f[on][:, :, None])[:, :, 0]
            for k, model, data in plan["second"]:
                a[k] = aba(model, data, q[k], v[k], total[k], *extra.get(k, ()))
        v = v + h * a
        hv = h * v
        ahead = pos_v + hv
        landed = []
        if self._limited:
            out = (ahead < self._lower_v) | (ahead > self._upper_v)
            if out.any():
                for k in np.flatnonzero(out.any(axis=1)).tolist():
                    v[k], stopped = self._limit_velocity(id_list[k], q[k], pos_v[k], v[k], h)
                    landed.append((k, stopped))
                hv = h * v
                ahead = pos_v + hv
        if self._vector_space:
            q = q + hv  # what pin.integrate does on revolute and prismatic joints (q + v h: v h == h v)
        else:
            integrate = pin.integrate
            q = np.array([integrate(model, qk, dq) for model, qk, dq in zip(plan["models"], q, hv, strict=True)])
        # The canonical (unwrapped) angle advances exactly as pin.integrate turns (cos, sin).
        pos_v = ahead
        for k, stopped in landed:
            q[k], pos_v[k], v[k] = self._land(id_list[k], q[k], pos_v[k], v[k], stopped)
        return q, v, pos_v

    # --- the floating-base step (see the module docstring)

    def _step_floating(self, command: np.ndarray, substeps: np.ndarray) -> None:
        n, nv, vi = self.num_envs, self.model.nv, self._v_idx
        command_v = np.zeros((n, nv))
        command_v[:, vi[self.robot.actuated_index]] = command
        pos_v = np.zeros((n, nv))
        pos_v[:, vi] = self._angle
        everyone = np.arange(n)
        for k in range(int(substeps.max())):
            if substeps.min() > k:
                self._physics_step_floating(everyone, slice(None), command_v, pos_v)
            else:
                ids = np.flatnonzero(substeps > k)
                self._physics_step_floating(ids, ids, command_v[ids], pos_v)
        self._angle[:] = pos_v[:, vi]

    def _physics_step_floating(self, ids: np.ndarray, rows, command_v: np.ndarray, pos_v_all: np.ndarray) -> None:
        """One physics step of envs ``ids`` (``rows``: the same as an index, a slice when all): state in
        self._q, self._v and ``pos_v_all`` (N, nv, the canonical joint positions in v-order), advanced in
        place."""
        h, nv, n_feet = self.dt, self.model.nv, len(self.robot.feet)
        q, v = self._q[rows], self._v[rows]
        if not math.isfinite(q.sum() + v.sum()):
            finite = np.isfinite(q).all(axis=1) & np.isfinite(v).all(axis=1)
            self.unconverged_steps[ids[~finite]] += 1
            ids, command_v = ids[finite], command_v[finite]
            if ids.size == 0:
                return
            rows, q, v = ids, q[finite], v[finite]
        pos_v = pos_v_all[rows]
        n = len(ids)
        force = self._actuator(rows, command_v, pos_v, v, h) - self._damping_v[rows] * v
        bias = np.empty((n, nv))
        inverse_inertia = np.empty((n, nv, nv))
        foot_jacobian = np.empty((n, n_feet, 6, nv))
        foot_centre = np.empty((n, n_feet, 3))
        zero = np.zeros(nv)
        kinematics = self.constraints.kinematics
        forces = self._link_forces
        for k, i in enumerate(ids.tolist()):
            model, data = self._implicit[i], self._datas[i]
            inverse_inertia[k] = pin.computeMinverse(model, data, q[k])  # also places the joints (oMi)
            if forces is not None and forces[i].any():
                bias[k] = pin.rnea(model, data, q[k], v[k], zero, self._external_forces(i, data))
            else:
                bias[k] = pin.rnea(model, data, q[k], v[k], zero)
            kinematics(model, data, q[k], foot_jacobian[k], foot_centre[k])
        # computeMinverse fills the upper triangle only.
        flat = inverse_inertia.reshape(n, nv * nv)
        flat[:, self._minv_lower] = flat[:, self._minv_upper]
        v_free = v + h * np.matmul(inverse_inertia, (force - bias)[:, :, None])[:, :, 0]
        solved = self.constraints.solve(
            rows,
            inverse_inertia,
            v_free,
            foot_jacobian,
            foot_centre,
            pos_v,
            self._mu[rows],
            self._friction_bound(rows, v),
        )
        v_next = solved.v_next
        dq = h * v_next
        for k, i in enumerate(ids.tolist()):
            q[k] = pin.integrate(self._implicit[i], q[k], dq[k])
        pos_v += dq
        if solved.lower_impulse.any() or solved.upper_impulse.any():
            self._land_floating(q, pos_v, v_next, solved)
        self._q[rows], self._v[rows], pos_v_all[rows] = q, v_next, pos_v
        self._foot_force[rows] = solved.normal_impulse / h
        self.unconverged_steps[rows] += ~solved.converged
        self.solver_iterations[rows] = solved.iterations

    def _land_floating(self, q: np.ndarray, pos_v: np.ndarray, v: np.ndarray, solved) -> None:
        """In place: dofs whose limit acted and that ended on it (to within the solve's round-off) sit
        exactly on it, and a dof resting on its limit keeps no velocity into it (what is left there is
        below the solver tolerance: an impact into the limit is taken by the next step's solve)."""
        snap = SNAP_TOLERANCE
        at_lower = (solved.lower_impulse > 0.0) & (np.abs(pos_v - self._lower_v) <= snap)
        at_upper = (solved.upper_impulse > 0.0) & (np.abs(pos_v - self._upper_v) <= snap)
        for limit, at, sign in ((self._lower_v, at_lower, 1.0), (self._upper_v, at_upper, -1.0)):
            rows, dofs = np.nonzero(at)
            pos_v[rows, dofs] = limit[dofs]
            q[rows, self._limit_q_idx[dofs]] = limit[dofs]
            slow = sign * v[rows, dofs] < 0.0
            slow &= np.abs(v[rows, dofs]) <= snap / self.dt
            v[rows[slow], dofs[slow]] = 0.0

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
        minv = self._layout.minverse(model, self._datas[i], q)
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
        base = self._layout.base_from_pin(self._q, self._v) if self.robot.floating_base else None
        return JointState(self._angle.copy(), self._v[:, self._v_idx].copy(), base)

    def mimic_state(self) -> tuple[np.ndarray, np.ndarray]:
        """(N, M) positions and velocities of ``robot.mimic_joints``: Pinocchio's mimic joints have no
        coordinates of their own (``reference.py``), so these are the relation itself, exact."""
        return self.robot.mimic_positions(self._angle), self.robot.mimic_velocities(self._v[:, self._v_idx])

    def forward_dynamics(self, state: JointState, joint_torque: np.ndarray) -> np.ndarray:
        """Accelerations at ``state`` (contacts bypassed; held link forces too). A floating base's
        first six columns: d/dt lin_vel_w = R (a_lin + w x v_lin) and d/dt ang_vel_b = a_ang, from
        Pinocchio's free-flyer acceleration (a_lin, a_ang), the derivative of its base-frame twist."""
        self._check_state(state, self.num_envs)
        lay, floating = self._layout, state.base is not None
        out = np.empty((self.num_envs, (BASE_DOFS if floating else 0) + self.robot.n_joints))
        if floating:
            base_q, base_v = lay.base_to_pin(state.base)
            rotation = rotation_of_wxyz(base_q[:, [6, 3, 4, 5]])
        for i in range(self.num_envs):
            if floating:
                q = lay.to_pin_q(state.joint_pos[i], base_q[i])
                v = lay.to_pin_v(state.joint_vel[i], base_v[i])
            else:
                q = lay.to_pin_q(state.joint_pos[i])
                v = lay.to_pin_v(state.joint_vel[i])
            a = self._acceleration(i, q, v, lay.to_pin_v(joint_torque[i]), self.dt, implicit=False)
            if floating:
                out[i, :3] = rotation[i] @ (a[:3] + np.cross(v[3:6], v[:3]))
                out[i, 3:BASE_DOFS] = a[3:6]
                out[i, BASE_DOFS:] = a[self._v_idx]
            else:
                out[i] = a[self._v_idx]
        return out

    def untrusted(self) -> np.ndarray:
        """Environments with an unconverged constraint solve (or a non-finite state) since their reset."""
        if not self.robot.floating_base:
            return super().untrusted()
        return self.unconverged_steps > 0

    def foot_contacts(self) -> FootContacts:
        """Per foot: the ground's normal impulse / dt at the last physics step (N), in contact where
        it is positive; zeros after a reset."""
        if not self.robot.feet:
            return super().foot_contacts()
        return FootContacts(self._foot_force.copy(), self._foot_force > 0.0)

    def set_uneven_ground(self, ground: TileGround | None) -> None:
        """Tiles under the feet (``terrain.TileGround``: each foot stands on the tile under its
        sphere's centre, flat, normal +z), or the plane with None."""
        if not self.robot.floating_base:
            raise UnsupportedParamError(f"robot '{self.robot.name}' is fixed to the world: it has no ground")
        self.constraints.ground_height = ground

    def set_ground_slope(self, slope_rad: np.ndarray) -> None:
        if not self.robot.floating_base:
            raise UnsupportedParamError(f"robot '{self.robot.name}' is fixed to the world: it has no ground to tilt")
        slope = np.broadcast_to(np.asarray(slope_rad, dtype=float).reshape(-1), (self.num_envs,))
        self._gravity[:] = gravity_in_plane(slope)
        for i in range(self.num_envs):
            self._set_gravity(i)

    def _set_gravity(self, i: int) -> None:
        for model in (self._models[i], self._implicit[i]):
            model.gravity.linear = self._gravity[i]

    def apply_link_forces(self, forces_n: np.ndarray) -> None:
        """Hold world-frame forces (N, L, 3) at the links' COMs until replaced (or the env is reset);
        each physics step expresses them in the links' joint frames as ``fext`` of aba / rnea."""
        forces = np.asarray(forces_n, dtype=np.float64)
        expected = (self.num_envs, len(self.robot.link_names), 3)
        if forces.shape != expected:
            raise ValueError(f"link forces have shape {forces.shape}, expected {expected}")
        self._link_forces = forces.copy() if np.any(forces) else None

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
            for li, (_, placement) in enumerate(self._link_frames):
                self._com_in_joint[i, li] = placement.act(com[k, li])
            if r.floating_base:
                self._set_gravity(i)
        if r.floating_base:
            self._mu[env_ids] = params.foot_friction(r)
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
