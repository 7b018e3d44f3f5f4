"""Rigid frictional point contacts against a (possibly tilted) ground plane, with Pinocchio 4.1.

Groundwork for floating-base robots: one velocity-level (impulse) time step of a Pinocchio model
whose root is a free flyer, its contact points (spheres of radius r centred on named frames)
against the plane ``n . x = ground_offset_m``.

Solver path: Pinocchio 4.1's own constraint API, end to end (no hand-built Delassus matrix):
``PointContactConstraintModel`` (Coulomb cone via ``setFriction``) wrapped as ``pin.ConstraintModel``
-> ``getConstraintsJacobian`` -> ``ConstraintCholeskyDecomposition.compute`` -> the Delassus matrix
``G = J M^-1 J^T`` -> ``PGSConstraintSolver`` (default) or ``ADMMConstraintSolver``, both with
``solve_ncp=True`` (the true Coulomb NCP via the De Saxce correction, not its convex relaxation) ->
``retrieveConstraintImpulses()``.

The step, at timestep dt (semi-implicit Euler, the scheme of ``PinocchioSimulator``):
1. v_free = v + dt * aba(q, v, tau).
2. Per contact point: signed distance phi = n . (c - r n) - offset (negative = penetration).
   A contact is active when phi < margin_m.
3. Impulses lambda (N*s, per contact [t1, t2, n] in a ground frame whose z is the normal) solve
   lambda in the Coulomb cone, sigma = G lambda + g in its dual, lambda . sigma = 0, with
   g = J v_free + b and the normal bias b_n, the penetration correction added here (Pinocchio adds
   none for point contacts):
       b_n = phi / dt     for phi >= 0: a speculative contact may close its gap within this step but
                          no more, so a falling body lands on the plane instead of inside it;
       b_n = phi / tau    for phi < 0: Baumgarte-style, a penetration is pushed out with time
                          constant tau = penetration_time_constant_s (>= dt): the post-step normal
                          velocity is at least -phi / tau. It is a lower bound, so the momentum it
                          gives is not taken back: measured, a box started 2 mm deep (tau = 10 ms)
                          is out in 16 ms and hops 0.14 mm before settling. Resting contacts never
                          get there: they are caught within the margin and land at phi = 0.
4. v_next = v_free + M^-1 J^T lambda; q_next = integrate(q, v_next * dt).

What works (tests/sim/test_contact.py): resting contact (sum of normal forces = m g), sticking below
and sliding above the friction angle atan(mu) with acceleration g (sin th - mu cos th), free fall that
equals bare ``aba`` integration bit for bit, a sphere rolling at 5/7 g sin th (dt = 0.1 ms, see the
limitation below), the stated push-out of a penetration, a non-converged solve reported as such.
Cost: 115-150 us per step with 4 active contacts (PGS, warm-started) on the shared 2-core dev
machine under load; GUIDE section 7 measured 50-65 us for the same pipeline. What is not done:
contacts between bodies (only against the ground), rolling/torsional friction, restitution (the
contact is inelastic), and no geometry beyond points and spheres.

Traps met on the 4.1 wheel (commented where they bite):
- the ground (joint 0) must be joint1 and the body's joint joint2, or the Jacobian's sign flips
  (GUIDE section 7; not re-measured here). Measured here: the constraint Jacobian's rows are then the velocity of the body's point relative to the ground point,
  expressed in joint1's contact frame, normal last ([t1, t2, n]);
- ``pin.ConstraintModel(cm)`` copies ``cm``: later edits of ``cm`` do not reach it; edit the wrapped
  copy through ``constraint_model.extract()`` (a reference, also from a ``StdVec_ConstraintModel``);
- an ADMM solve on the Cholesky expression changes that expression's damping (GUIDE section 7; avoided,
  not re-measured): the solvers are given
  a dense copy of the Delassus matrix (``DelassusOperatorDense``) and the decomposition is recomputed
  every step anyway;
- Pinocchio's free-flyer quaternion is stored xyzw (MuJoCo's is wxyz);
- PGS needs many iterations cold-started near the friction angle (625 at 0.999 atan(mu), 1954 at
  1.001 atan(mu) on the test box; under 500 at 0.5 % off); at the default 1000 the first step there is
  reported unconverged;
- warm-start with the previous step's impulses (``setConstraintImpulseGuess``), keyed per contact:
  at rest the warm start satisfies the tolerances with 0 iterations;
- a result's ``iterations`` reads max_iterations + 1 when a solve runs out of iterations;
- PGS on the NCP is not guaranteed to converge: a box slammed onto the ground spinning (v = (0.5, 0.2,
  -2) m/s, omega = (1, -2, 0.5) rad/s, 500 N down) stays unconverged at 10000 PGS iterations, while
  ADMM converges in 25. The result says so (``converged`` False); the caller decides;
- ADMM (``solve_ncp``) stalls on sliding contacts at an absolute tolerance of 1e-10 (PGS does not):
  its default tolerance here is 1e-8.

Known limitation, measured: ``pin.integrate`` moves a free flyer along the screw (SE3 exponential)
of its twist, so a rolling sphere's centre swings on an arc about the contact point and dips into the
ground by ~r (omega dt)^2 / 2 per step; the penetration correction then pushes it out and does work. A
sphere rolling down 20 deg at dt = 1 ms penetrates 0.15 mm and accelerates 3.3 % too fast; at
dt = 0.1 ms, 1.4 um and 0.3 %. Sliding and resting bodies (no rotation) are unaffected. A
split-impulse (position-only) correction or an R3 x SO3 integration of the root would remove it.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import pinocchio as pin

CHOLESKY_DAMPING = 1e-10
"""Regularisation of the constraint Cholesky decomposition (dimensionless, on G). With four
coplanar contacts on one rigid body G (12x12) has rank 6 (as in the upstream example, a small
damping regularises the factorisation); 1e-10 keeps its effect on the impulses far below the solver tolerance."""


class ContactState(enum.Enum):
    INACTIVE = "inactive"
    """Farther from the ground than the margin: not in the problem."""
    OPEN = "open"
    """In the problem but separating: zero normal impulse."""
    STICKING = "sticking"
    """Pressed and not slipping: tangential speed after the step below the sliding tolerance."""
    SLIDING = "sliding"
    """Pressed and slipping: the friction force is on the cone's boundary, opposing the slip."""


@dataclass(frozen=True)
class ContactResult:
    """What one step's contact solve found, per contact point in the constructor's order."""

    normal_force_n: np.ndarray
    """(n_contacts,) N: normal impulse / dt, >= 0, zero for inactive and open contacts."""
    tangential_force_n: np.ndarray
    """(n_contacts, 3) N, world frame: friction force on the body (impulse / dt), in the plane."""
    signed_distance_m: np.ndarray
    """(n_contacts,) m, before the step: distance of the contact sphere to the ground, negative
    when it penetrates."""
    slip_velocity_m_per_s: np.ndarray
    """(n_contacts, 3) m/s, world frame: tangential velocity of the contact point after the step."""
    state: tuple[ContactState, ...]
    iterations: int
    """Solver iterations as the solver reports them (0 when no contact is active, or when the warm
    start already satisfies the tolerances); max_iterations + 1 when the budget ran out."""
    converged: bool
    """The solver reached its tolerances within max_iterations (True when no contact is active).
    When False the step is still returned, with the unconverged impulses: the caller decides."""

    @property
    def total_normal_force_n(self) -> float:
        return float(self.normal_force_n.sum())


def _frame_with_z(normal: np.ndarray) -> np.ndarray:
    """A rotation matrix whose third column is ``normal`` (unit): the contact frame's axes."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    t1 = np.cross(helper, normal)
    t1 /= np.linalg.norm(t1)
    t2 = np.cross(normal, t1)
    return np.column_stack([t1, t2, normal])


class RigidContactStep:
    """One time step of a free-flyer Pinocchio model with rigid, frictional point contacts.

    Args:
        model: a Pinocchio model whose contact frames move (a free-flyer root); not modified.
        contact_frames: names of the model's frames at the contact spheres' centres.
        radius_m: sphere radius per contact (or one for all), m; 0 for a point.
        friction: Coulomb coefficient mu (dimensionless), the same at every contact.
        timestep_s: dt, s.
        ground_normal: the plane's normal in the world frame (normalised here); gravity stays the
            model's, so tilting the normal tilts the ground under it.
        ground_offset_m: the plane is ``n . x = ground_offset_m``.
        penetration_time_constant_s: tau of the penetration correction (see module docstring);
            default 10 dt. Must be >= dt (a shorter one would overshoot each step).
        margin_m: a contact joins the problem when its signed distance is below this, m.
        solver: "pgs" (projected Gauss-Seidel) or "admm".
        max_iterations: per solve. PGS needed up to ~490 cold-started on the box at the friction
            angle, 0-30 warm-started.
        tolerance: absolute feasibility and complementarity tolerance of the solver (impulses in
            N*s, velocities in m/s); default 1e-10 for PGS, 1e-8 for ADMM (which stalls above 1e-9
            on sliding contacts: 1000 iterations unconverged at 1e-10, 8 on average at 1e-8).
        sliding_velocity_m_per_s: tangential speed above which a pressed contact counts as sliding.
    """

    def __init__(
        self,
        model: pin.Model,
        contact_frames: Sequence[str],
        radius_m: Sequence[float] | float,
        friction: float,
        timestep_s: float,
        ground_normal: Sequence[float] = (0.0, 0.0, 1.0),
        ground_offset_m: float = 0.0,
        penetration_time_constant_s: float | None = None,
        margin_m: float = 1e-3,
        solver: Literal["pgs", "admm"] = "pgs",
        max_iterations: int = 1000,
        tolerance: float | None = None,
        sliding_velocity_m_per_s: float = 1e-4,
    ):
        if timestep_s <= 0:
            raise ValueError(f"timestep_s must be > 0, got {timestep_s}")
        if friction < 0:
            raise ValueError(f"friction must be >= 0, got {friction}")
        tau = 10.0 * timestep_s if penetration_time_constant_s is None else penetration_time_constant_s
        if tau < timestep_s:
            raise ValueError(f"penetration_time_constant_s ({tau}) must be >= timestep_s ({timestep_s})")
        normal = np.asarray(ground_normal, dtype=float)
        if normal.shape != (3,) or np.linalg.norm(normal) == 0:
            raise ValueError(f"ground_normal must be a non-zero 3-vector, got {ground_normal}")
        if solver not in ("pgs", "admm"):
            raise ValueError(f"solver must be 'pgs' or 'admm', got {solver!r}")
        if tolerance is None:
            tolerance = 1e-10 if solver == "pgs" else 1e-8
        self.model = model
        self.data = model.createData()
        self.dt = float(timestep_s)
        self.friction = float(friction)
        self.normal = normal / np.linalg.norm(normal)
        self.ground_offset_m = float(ground_offset_m)
        self.penetration_time_constant_s = float(tau)
        self.margin_m = float(margin_m)
        self.sliding_velocity_m_per_s = float(sliding_velocity_m_per_s)
        self.solver_name = solver
        self.contact_frames = list(contact_frames)
        n_contacts = len(self.contact_frames)
        radii = np.broadcast_to(np.asarray(radius_m, dtype=float), (n_contacts,)).copy()
        if (radii < 0).any():
            raise ValueError(f"radius_m must be >= 0, got {radius_m}")
        self.radius_m = radii

        self._R_ground = _frame_with_z(self.normal)
        """World <- contact frame (columns t1, t2, n): the ground side of every contact."""
        self._locate_contacts(model)
        self._constraints = self._point_constraints(model)
        """One constraint per contact, built once; its placements are edited each step."""
        self._problems: dict[tuple[int, ...], tuple] = {}
        """Per set of active contacts: (models, datas, cholesky), built on first use."""
        self._previous_impulse = np.zeros((n_contacts, 3))
        """Last step's impulse per contact ([t1, t2, n], N*s): the warm start."""
        self._set_up_solver(solver, int(max_iterations), float(tolerance))

    def _locate_contacts(self, model: pin.Model) -> None:
        """Each contact's joint and sphere centre in that joint's frame; refuse frames that cannot touch."""
        n_contacts = len(self.contact_frames)
        self._joint = np.empty(n_contacts, dtype=int)
        self._centre_local = np.empty((n_contacts, 3))
        """Each contact sphere's centre in its parent joint's frame, m."""
        for k, name in enumerate(self.contact_frames):
            if not model.existFrame(name):
                raise ValueError(f"contact frame '{name}' is not a frame of the model")
            frame = model.frames[model.getFrameId(name)]
            if frame.parentJoint == 0:
                raise ValueError(f"contact frame '{name}' is fixed to the world: it cannot touch the ground")
            self._joint[k] = frame.parentJoint
            self._centre_local[k] = frame.placement.translation

        self._rows_per_joint = [(int(j), np.flatnonzero(self._joint == j)) for j in np.unique(self._joint)]
        self._radius_normal = self.radius_m[:, None] * self.normal
        """Per contact, m: from the sphere's centre to its lowest point, the contact point."""

    def _point_constraints(self, model: pin.Model) -> list:
        constraints = []
        for joint in self._joint:
            # Trap: the ground (joint 0) goes first. With the body as joint1 the Jacobian's sign flips.
            ground_frame = pin.SE3(self._R_ground, np.zeros(3))
            point = pin.PointContactConstraintModel(model, 0, ground_frame, int(joint), pin.SE3.Identity())
            point.setFriction(self.friction)
            constraints.append(point)
        return constraints

    def _set_up_solver(self, solver: str, max_iterations: int, tolerance: float) -> None:
        if solver == "pgs":
            self._solver = pin.PGSConstraintSolver()
            self._settings = pin.PGSSolverSettings()
            self._result = pin.PGSSolverResult()
        else:
            self._solver = pin.ADMMConstraintSolver()
            self._settings = pin.ADMMSolverSettings()
            self._result = pin.ADMMSolverResult()
            self._settings.mu_prox = 1e-8
        self._settings.max_iterations = max_iterations
        self._settings.absolute_feasibility_tol = tolerance
        self._settings.absolute_complementarity_tol = tolerance
        self._settings.relative_feasibility_tol = 0.0
        self._settings.relative_complementarity_tol = 0.0
        self._settings.solve_ncp = True  # true Coulomb friction, not the convex (CCP) relaxation
        self._settings.stat_record = False

    @property
    def num_contacts(self) -> int:
        return len(self.contact_frames)

    def reset(self) -> None:
        """Forget the warm start (call when the state jumps, e.g. on an episode reset)."""
        self._previous_impulse[:] = 0.0

    def _problem(self, active: tuple[int, ...]):
        if active not in self._problems:
            models = pin.StdVec_ConstraintModel()
            for k in active:
                models.append(pin.ConstraintModel(self._constraints[k]))  # a copy: edit via extract()
            datas = pin.StdVec_ConstraintData()
            for cm in models:
                datas.append(cm.createData())
            cholesky = pin.ConstraintCholeskyDecomposition(self.model, self.data, models, datas)
            self._problems[active] = (models, datas, cholesky)
        return self._problems[active]

    def signed_distances_m(self, q: np.ndarray) -> np.ndarray:
        """(n_contacts,) m: each contact sphere's distance to the ground at q, negative inside."""
        pin.forwardKinematics(self.model, self.data, q)
        return self._geometry()[0]

    def _geometry(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """From data.oMi, per contact: signed distance (m), contact point in the world and in its
        joint's frame (m). Vectorised per joint: each oMi read from Python copies an SE3."""
        points_world = np.empty((self.num_contacts, 3))
        points_local = np.empty((self.num_contacts, 3))
        for joint, rows in self._rows_per_joint:
            homogeneous = self.data.oMi[joint].homogeneous
            rotation, translation = homogeneous[:3, :3], homogeneous[:3, 3]
            points_world[rows] = self._centre_local[rows] @ rotation.T + translation - self._radius_normal[rows]
            points_local[rows] = (points_world[rows] - translation) @ rotation
        distances = points_world @ self.normal - self.ground_offset_m
        return distances, points_world, points_local

    def step(self, q: np.ndarray, v: np.ndarray, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, ContactResult]:
        """Advance (q, v) by dt under generalized forces tau (nv, N or N*m). Returns q, v, contacts."""
        model, data, dt = self.model, self.data, self.dt
        v_free = v + dt * pin.aba(model, data, q, v, tau)
        pin.forwardKinematics(model, data, q)
        distances, points_world, points_local = self._geometry()
        active_index = np.flatnonzero(distances < self.margin_m)
        active = tuple(int(k) for k in active_index)
        impulse = np.zeros((self.num_contacts, 3))
        slip_local = np.zeros((self.num_contacts, 2))
        iterations, converged = 0, True
        if not active:
            v_next = v_free
        else:
            v_next, lam, J, iterations, converged = self._solve(
                q, v, tau, v_free, active, distances, points_world, points_local
            )
            impulse[active_index] = lam.reshape(-1, 3)
            slip_local[active_index] = (J @ v_next).reshape(-1, 3)[:, :2]
        self._previous_impulse = impulse
        q_next = pin.integrate(model, q, v_next * dt)
        return q_next, v_next, self._result_of(impulse, slip_local, distances, active, iterations, converged)

    def _solve(self, q, v, tau, v_free, active: tuple[int, ...], distances, points_world, points_local):
        """The impulses of the active contacts and the velocity after them: (v_next, lambda, J,
        iterations, converged)."""
        model, data, dt = self.model, self.data, self.dt
        active_index = np.asarray(active, dtype=int)
        models, datas, cholesky = self._problem(active)
        ground_points = points_world - distances[:, None] * self.normal
        for cm, k in zip(models, active, strict=True):
            point = cm.extract()  # a reference into the wrapped copy, which is what the solver reads
            # Only translations change: joint1's rotation (the contact frame, z = normal) is set once,
            # and joint2's rotation does not enter a point contact's Jacobian (measured: J is the
            # point's velocity in joint1's frame whatever joint2's rotation).
            point.joint1_placement.translation = ground_points[k]
            point.joint2_placement.translation = points_local[k]
        # The Cholesky decomposition reads the joint-space inertia from data: compute it first.
        pin.crba(model, data, q, pin.Convention.WORLD)
        for cm, cd in zip(models, datas, strict=True):
            cm.calc(model, data, cd)
        J = pin.getConstraintsJacobian(model, data, models, datas)
        phi = distances[active_index]
        bias = np.where(phi >= 0.0, phi / dt, phi / self.penetration_time_constant_s)
        g = J @ v_free
        g[2::3] += bias  # rows are [t1, t2, n] per contact
        cholesky.compute(model, data, models, datas, CHOLESKY_DAMPING)
        # A dense copy: an ADMM solve on the Cholesky expression itself changes its damping.
        delassus = pin.DelassusOperatorDense(cholesky.getDelassusOperatorCholeskyExpression().matrix())
        self._result.setConstraintImpulseGuess(self._previous_impulse[active_index].reshape(-1))
        solved = self._solver.solve(delassus, g, models, datas, self._settings, self._result)
        converged = bool(solved) and bool(self._result.converged)
        iterations = int(self._result.iterations)
        lam = np.asarray(self._result.retrieveConstraintImpulses(), dtype=float).reshape(-1)
        if not np.all(np.isfinite(lam)):
            converged = False
            lam = np.zeros_like(lam)
        # v_free + M^-1 J^T lambda, through aba (cheaper from Python than a dense solve with M).
        v_next = v + dt * pin.aba(model, data, q, v, tau + J.T @ lam / dt)
        return v_next, lam, J, iterations, converged

    def _result_of(self, impulse, slip_local, distances, active, iterations: int, converged: bool) -> ContactResult:
        dt = self.dt
        normal_force = impulse[:, 2] / dt
        slip_world = slip_local @ self._R_ground[:, :2].T
        slip_speed = np.linalg.norm(slip_local, axis=1)
        states = tuple(
            ContactState.INACTIVE
            if k not in active
            else ContactState.OPEN
            if normal_force[k] <= 0.0
            else ContactState.SLIDING
            if slip_speed[k] > self.sliding_velocity_m_per_s
            else ContactState.STICKING
            for k in range(self.num_contacts)
        )
        return ContactResult(
            normal_force_n=normal_force,
            tangential_force_n=(impulse[:, :2] / dt) @ self._R_ground[:, :2].T,
            signed_distance_m=distances,
            slip_velocity_m_per_s=slip_world,
            state=states,
            iterations=iterations,
            converged=converged,
        )


# --- a floating-base robot's whole step: feet on the ground, joint friction and joint limits


ADMM_LANCZOS_SIZE = 3
"""Krylov size of ADMM's estimate of the Delassus matrix's largest eigenvalue (its spectral rho rule).
Pinocchio's default is the problem size (a full Lanczos every solve): measured on a standing Go1, 42 us
per solve at the default, 10.5 us at 3, with the same 3.5 iterations on average."""
ADMM_ANDERSON_CAPACITY = 5
"""Anderson acceleration of ADMM: measured on 500 dynamic Go1 steps (scaled), 71 -> 46 iterations on
average, 402 -> 145 at most; airborne (joint friction only) 24 -> 9."""
ADMM_MU_PROX = 1e-8
"""ADMM's proximal regularisation (on the scaled problem, whose G has a unit diagonal)."""
ADMM_KEEP_ITERATIONS = 10
"""The "auto" solver keeps ADMM first for an environment while ADMM converges within this many."""
AUTO_PGS_ITERATIONS = 50
"""The "auto" solver's PGS budget, on problems without feet (joint friction and limits only), before it
hands them to ADMM; problems with feet go to ADMM directly. Measured on the Go1: airborne, PGS
converges in 0-1 warm iterations (~5 us) where scaled ADMM takes 9; standing, PGS needs 40-55 per step
(six redundant rows, see the class docstring) and ADMM 3-4; in dynamic one- and two-foot stance PGS
cycles (27 of 185 problems unconverged even at 10000 iterations) and ADMM converges."""
UNLIMITED = 1e30
"""Stand-in for an infinite position limit in the row arithmetic (no inf - inf)."""


@dataclass(frozen=True)
class StepImpulses:
    """What one physics step's constraint solve found for a batch of environments (rows in ``ids`` order)."""

    v_next: np.ndarray
    """(n, nv) the velocity after the step's constraint impulses."""
    normal_impulse: np.ndarray
    """(n, F) N*s: the ground's normal impulse on each foot (0 where the foot is out of the problem)."""
    lower_impulse: np.ndarray
    """(n, nv) N*m*s: the impulse of each dof's lower position limit (>= 0; 0 out of the problem)."""
    upper_impulse: np.ndarray
    """(n, nv): the same for the upper limit (>= 0, acting towards -v)."""
    converged: np.ndarray
    """(n,) bool: the solver met its tolerances (True where there was nothing to solve)."""
    iterations: np.ndarray
    """(n,) solver iterations (max_iterations + 1 where the budget ran out)."""


class _Problem:
    """One choice of rows in play: the Pinocchio constraint models that give the solver its sets, in row
    order, references into them for the per-environment values (mu, friction bounds), and the row
    bookkeeping of the choice."""

    def __init__(self, owner: FloatingBaseConstraints, in_play: np.ndarray):
        model, data, nv, n_feet = owner.model, owner.data, owner.model.nv, owner.n_feet
        c = 3 * n_feet
        self.rows = np.flatnonzero(in_play)
        """The rows of the full layout in play, in order."""
        self.feet = np.flatnonzero(in_play[0:c:3])
        self.contact_rows = self.rows[self.rows < c]
        self.selection = owner.selection_rows[self.rows[self.rows >= c] - c]
        """(rows past the feet, nv): their constant Jacobian rows (+-1 on one dof)."""
        self.friction_dofs = np.flatnonzero(in_play[c : c + nv])
        self.friction_scale = owner.row_scale[c + self.friction_dofs]
        lower = np.flatnonzero(in_play[c + nv : c + 2 * nv])
        upper = np.flatnonzero(in_play[c + 2 * nv :])
        self.models = pin.StdVec_ConstraintModel()
        for f in self.feet:
            # Only the cone is read from these: the solver is handed the Delassus matrix and the
            # constraint velocities, built from Pinocchio's frame Jacobians in the caller's rows.
            point = pin.PointContactConstraintModel(
                model, 0, pin.SE3.Identity(), int(owner.foot_joints[f]), pin.SE3.Identity()
            )
            self.models.append(pin.ConstraintModel(point))
        friction_index = None
        if self.friction_dofs.size:
            joints = pin.StdVec_Index([int(owner.joint_of_dof[d]) for d in self.friction_dofs])
            friction = pin.JointFrictionConstraintModel(model, joints, -np.ones(nv), np.ones(nv))
            friction.setTimeStep(owner.dt)  # its bounds are forces; the box is on impulses
            if list(friction.getActiveDofs()) != self.friction_dofs.tolist():
                raise RuntimeError("JointFrictionConstraintModel orders its rows differently from the dofs")
            friction_index = len(self.models)
            self.models.append(pin.ConstraintModel(friction))
        if lower.size or upper.size:
            dofs = np.union1d(lower, upper)
            lower_q = np.full(model.nq, -np.inf)
            upper_q = np.full(model.nq, np.inf)
            lower_q[owner.q_of_dof[lower]] = owner.lower_v[lower]
            upper_q[owner.q_of_dof[upper]] = owner.upper_v[upper]
            joints = pin.StdVec_Index([int(owner.joint_of_dof[d]) for d in dofs])
            limit = pin.JointLimitConstraintModel(model, joints, lower_q, upper_q, np.zeros(model.nq))
            # Rows: the lower limits in joint order, then the upper ones -- the layout's order.
            expected = np.concatenate([owner.lower_v[lower], owner.upper_v[upper]])
            if limit.lowerResidualSize() != lower.size or not np.array_equal(
                limit.getActivablePositionLimit(), expected
            ):
                raise RuntimeError("JointLimitConstraintModel selected other limit rows than asked")
            self.models.append(pin.ConstraintModel(limit))
        self.datas = pin.StdVec_ConstraintData()
        for cm in self.models:
            self.datas.append(cm.createData())
        for cm, cd in zip(self.models, self.datas, strict=True):
            cm.calc(model, data, cd)
        # References into the vectors' elements (filled above: the vectors no longer reallocate).
        self._points = [self.models[k].extract() for k in range(self.feet.size)]
        self._friction = None if friction_index is None else (self.models[friction_index], self.datas[friction_index])
        self._mu = b""
        self._bound = b""
        """The coefficients and bounds the sets hold now, as bytes (set only when they change)."""

    def configure(self, model: pin.Model, data: pin.Data, mu: np.ndarray, bound: np.ndarray) -> None:
        """Give the sets an environment's friction coefficients (per foot in play) and Coulomb bounds
        (per friction row, forces)."""
        key = mu.tobytes()
        if key != self._mu:
            for point, value in zip(self._points, mu.tolist(), strict=True):
                point.setFriction(value)
            self._mu = key
        key = bound.tobytes()
        if self._friction is not None and key != self._bound:
            cm, cd = self._friction
            friction = cm.extract()
            friction.setFrictionLowerLimit(-bound)  # one per row (the constructor takes nv)
            friction.setFrictionUpperLimit(bound)
            cm.calc(model, data, cd)  # the box the solvers read is the data's (impulses, set by calc)
            self._bound = key


class FloatingBaseConstraints:
    """The constraint problem of one physics step of N floating-base robots of one model: the feet
    (spheres) against the ground plane z = 0, the joints' Coulomb friction and their position limits,
    all in one velocity-level NCP solved by Pinocchio 4.1's constraint solvers.

    The step it serves (``PinocchioSimulator``): the unconstrained velocity v_free = v + h W (tau - D v
    - b(q, v)), W = (M + armature + h D)^-1 the inverse inertia of the step with implicit damping (the
    caller's), then impulses lambda with v_next = v_free + W J^T lambda, where the rows of J, one NCP:
    - per foot in the problem, [x, y, z] (world axes; z the ground normal, last as Pinocchio's cone
      wants it): the velocity of the sphere's lowest point, from Pinocchio's frame Jacobian of its
      centre (LOCAL_WORLD_ALIGNED) moved by -r n; Coulomb cone with the foot's mu, the true NCP
      (``solve_ncp``: De Saxce correction). Bias b_n = phi / dt for phi >= 0 (speculative: a foot
      lands on the plane, not in it), phi / tau for phi < 0 (penetration pushed out with time
      constant tau), as ``RigidContactStep``. A foot joins the problem when its predicted distance
      phi + dt v_n(v_free) is below ``margin_m``;
    - per joint with friction, its velocity: a box |lambda| <= F dt (``JointFrictionConstraintModel``):
      Coulomb friction resolved on the step's final velocity, so a joint sticks exactly when friction
      can hold it against everything else acting in the step, feet included;
    - per limit within reach of the step (``JointLimitConstraintModel``), the joint's velocity away
      from it, non-negative orthant, bias (q - lower) / dt (resp. (upper - q) / dt): a joint lands
      exactly on its limit within the step (rigid, inelastic; the caller snaps round-off). A limit is
      within reach when the joint's predicted position q + dt v_free is within dt x ``limit_speed``
      of it: the distance the joint could cover at that speed in one step.
    Solved together, a foot's impulse cannot move a joint that its friction holds, nor push one
    through its limit. The solver gets a dense Delassus matrix G = J W J^T (``DelassusOperatorDense``)
    and g = J v_free + b; the constraint models only give it their sets. Problems are cached by their
    choice of rows (shared by the environments, which hold the same model structure); environments
    with the same choice are assembled together; each keeps its previous impulses per row as the warm
    start.

    Why ADMM by default: with four sticking feet and twelve sticking joints the problem has 24 rows
    on 18 dofs (six redundant: G is singular), where projected Gauss-Seidel converges linearly and
    slowly -- measured on a standing Go1 at tolerance 1e-8, warm-started: 40-55 iterations per step,
    and about one step in 150 out of its 1000 -- while ADMM (a Cholesky factorisation of G + rho I
    inside) needs 3-4 on average and converged on every step.
    """

    def __init__(
        self,
        model: pin.Model,
        foot_frames: Sequence[int],
        radius_m: np.ndarray,
        joint_dofs: np.ndarray,
        lower_v: np.ndarray,
        upper_v: np.ndarray,
        limit_speed_v: np.ndarray,
        timestep_s: float,
        num_envs: int,
        reference_q: np.ndarray,
        solver: Literal["auto", "pgs", "admm"] = "auto",
        max_iterations: int = 1000,
        tolerance: float = 1e-8,
        margin_m: float = 1e-3,
        penetration_time_constant_s: float | None = None,
        normal_compliance_m_per_n: float = 0.0,
    ):
        if solver not in ("auto", "pgs", "admm"):
            raise ValueError(f"solver must be 'auto', 'pgs' or 'admm', got {solver!r}")
        self.model = model
        self.data = model.createData()
        self.dt = float(timestep_s)
        self.tau = 10.0 * self.dt if penetration_time_constant_s is None else float(penetration_time_constant_s)
        if self.tau < self.dt:
            raise ValueError(f"penetration_time_constant_s ({self.tau}) must be >= timestep_s ({self.dt})")
        self.margin_m = float(margin_m)
        self.foot_frames = [int(f) for f in foot_frames]
        self.foot_joints = np.array([model.frames[f].parentJoint for f in self.foot_frames], dtype=np.int64)
        self.radius_m = np.asarray(radius_m, dtype=float)
        if self.radius_m.shape != (len(self.foot_frames),) or np.any(self.radius_m <= 0):
            raise ValueError(f"radius_m must be one positive radius per foot, got {radius_m}")
        if normal_compliance_m_per_n < 0:
            raise ValueError(f"normal_compliance_m_per_n must be >= 0, got {normal_compliance_m_per_n}")
        self.normal_compliance_m_per_n = float(normal_compliance_m_per_n)
        self.ground_height = None
        """Optional uneven ground: a callable (foot centres' xy (n, F, 2), env indices (n,)) -> the
        ground's height under each foot (n, F), m; None: the plane z = 0 (``terrain.TileGround``)."""
        nv, n_feet = model.nv, len(self.foot_frames)
        self.n_feet = n_feet
        # From a centre's frame Jacobian [v; w] (world axes) to its lowest point's velocity: v + w x (-r z).
        self._to_contact_point = np.zeros((n_feet, 3, 6))
        self._to_contact_point[:, :, :3] = np.eye(3)
        self._to_contact_point[:, 0, 4] = -self.radius_m
        self._to_contact_point[:, 1, 3] = self.radius_m
        self.joint_of_dof = np.zeros(nv, dtype=np.int64)
        for j in range(1, model.njoints):
            self.joint_of_dof[model.idx_vs[j] : model.idx_vs[j] + model.nvs[j]] = j
        self.q_of_dof = np.zeros(nv, dtype=np.int64)
        joint_dofs = np.asarray(joint_dofs, dtype=np.int64)
        self.lower_v, self.upper_v = np.asarray(lower_v, dtype=float), np.asarray(upper_v, dtype=float)
        limited = np.zeros(nv, dtype=bool)
        for d in joint_dofs:
            j = int(self.joint_of_dof[d])
            self.q_of_dof[d] = model.idx_qs[j]
            limited[d] = np.isfinite(self.lower_v[d]) or np.isfinite(self.upper_v[d])
            if limited[d] and (model.nqs[j] != 1 or model.nvs[j] != 1):
                raise ValueError(f"dof {d}: a position limit on a joint with nq != 1 is not supported")
        # Finite stand-ins; dofs that are not joints (the base) or unlimited never come within reach.
        self._lower = np.where(limited & np.isfinite(self.lower_v), self.lower_v, -UNLIMITED)
        self._upper = np.where(limited & np.isfinite(self.upper_v), self.upper_v, UNLIMITED)
        self._reach_speed = np.tile(np.asarray(limit_speed_v, dtype=float), 2)
        # Row layout of every environment's full problem: 3 per foot, then per dof its friction, its
        # lower and its upper limit; a problem is the subset of rows in play.
        self.rows = 3 * n_feet + 3 * nv
        self.row_scale = self._row_scales(np.asarray(reference_q, dtype=float))
        """Per row of the layout: the Jacobi preconditioning factor s (see ``_row_scales``)."""
        dof_scale = self.row_scale[3 * n_feet :, None]
        self.selection_rows = dof_scale * np.concatenate([np.eye(nv), np.eye(nv), -np.eye(nv)])
        """The constant (scaled) Jacobian rows past the feet (an upper limit's row: the velocity away from it)."""
        # A compliant normal (c m/N): the row's velocity gets + c lambda / (dt tau), so that at rest
        # phi / tau + c lambda / (dt tau) = 0, i.e. phi = -c F: the foot sinks c per newton it carries.
        self._normal_compliance = self.row_scale[2 : 3 * n_feet : 3] ** 2 * (
            self.normal_compliance_m_per_n / (self.dt * self.tau)
        )
        self.previous = np.zeros((num_envs, self.rows))
        """Per environment: the last step's impulse per row (the warm start), 0 on rows out of play."""
        self._problems: dict[bytes, _Problem] = {}
        self._set_up_solver(solver, int(max_iterations), float(tolerance), num_envs)

    def _row_scales(self, q: np.ndarray) -> np.ndarray:
        """Jacobi preconditioning: every row scaled by s = 1 / sqrt(G_ii) at ``q`` (the stand pose),
        one factor per foot (its three rows alike: the cone is invariant under it) and one per dof.
        Solved for lambda' = lambda / s with G' = S G S and g' = S g, boxes scaled by 1 / s. Why: a
        foot's rows have G_ii ~ 3-7 (m/s per N s), a light calf's friction row ~ 270; ADMM's penalty
        fits neither scale at once -- measured on 500 dynamic Go1 steps, unscaled ADMM left 61
        unconverged at 1000 iterations, scaled none (PGS is invariant to the scaling). Fixed at one
        pose so that the scaled boxes change only with the parameters."""
        model, data, nv = self.model, self.data, self.model.nv
        inverse = pin.computeMinverse(model, data, q)
        inverse = np.triu(inverse) + np.triu(inverse, 1).T
        jacobian = np.empty((self.n_feet, 6, nv))
        centre = np.empty((self.n_feet, 3))
        self.kinematics(model, data, q, jacobian, centre)
        normal = np.matmul(self._to_contact_point, jacobian)[:, 2]
        foot_g = np.einsum("fi,ij,fj->f", normal, inverse, normal)
        dof_g = np.diag(inverse).copy()
        dof_g[dof_g <= 0.0] = 1.0
        return 1.0 / np.sqrt(np.concatenate([np.repeat(foot_g, 3), np.tile(dof_g, 3)]))

    def _set_up_solver(self, solver: str, max_iterations: int, tolerance: float, num_envs: int) -> None:
        self.solver_name = solver
        self.max_iterations = max_iterations

        def settings_of(kind: str, budget: int):
            settings = pin.PGSSolverSettings() if kind == "pgs" else pin.ADMMSolverSettings()
            settings.max_iterations = budget
            settings.absolute_feasibility_tol = tolerance
            settings.absolute_complementarity_tol = tolerance
            settings.relative_feasibility_tol = 0.0
            settings.relative_complementarity_tol = 0.0
            settings.solve_ncp = True  # true Coulomb friction, not the convex (CCP) relaxation
            settings.stat_record = False
            if kind == "admm":
                settings.mu_prox = ADMM_MU_PROX
                settings.lanczos_size = ADMM_LANCZOS_SIZE
                settings.anderson_capacity = ADMM_ANDERSON_CAPACITY
            return settings

        pgs = (pin.PGSConstraintSolver(), pin.PGSSolverResult())
        admm = (pin.ADMMConstraintSolver(), pin.ADMMSolverResult())
        self._pgs_short = (pgs[0], settings_of("pgs", AUTO_PGS_ITERATIONS), pgs[1])
        self._pgs_full = (pgs[0], settings_of("pgs", max_iterations), pgs[1])
        self._admm = (admm[0], settings_of("admm", max_iterations), admm[1])
        self.prefer_admm = np.zeros(num_envs, dtype=bool)
        """Per environment ("auto"): ADMM first at the next step (it converged quickly at the last)."""

    def _stages(self, env: int) -> tuple:
        """The solvers to try in turn for an environment's problem (see AUTO_PGS_ITERATIONS)."""
        if self.solver_name == "pgs":
            return (self._pgs_full,)
        if self.solver_name == "admm":
            return (self._admm,)
        if self.prefer_admm[env]:
            return (self._admm, self._pgs_full)
        return (self._pgs_short, self._admm, self._pgs_full)

    def reset(self, env_ids: np.ndarray) -> None:
        """Forget the warm start of ``env_ids`` (their state jumped)."""
        self.previous[env_ids] = 0.0
        self.prefer_admm[env_ids] = False

    def kinematics(
        self, model: pin.Model, data: pin.Data, q: np.ndarray, jacobian_out: np.ndarray, centre_out: np.ndarray
    ) -> None:
        """Per foot, the frame Jacobian (6, nv) of its sphere's centre (LOCAL_WORLD_ALIGNED: the
        centre's velocity and the angular velocity, world axes) into ``jacobian_out`` (F, 6, nv) and
        its world position into ``centre_out`` (F, 3)."""
        pin.computeJointJacobians(model, data, q)
        aligned = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        for k, frame in enumerate(self.foot_frames):
            jacobian_out[k] = pin.getFrameJacobian(model, data, frame, aligned)
            centre_out[k] = pin.updateFramePlacement(model, data, frame).translation

    def solve(
        self,
        ids,
        inverse_inertia: np.ndarray,
        v_free: np.ndarray,
        foot_jacobian: np.ndarray,
        foot_centre: np.ndarray,
        joint_pos_v: np.ndarray,
        mu: np.ndarray,
        friction_bound: np.ndarray,
    ) -> StepImpulses:
        """The impulses of one step for environments ``ids`` (n indices, or a slice of all): their step
        inverse inertia W (n, nv, nv), unconstrained velocity (n, nv), foot Jacobians and centres
        (``kinematics``: (n, F, 6, nv), (n, F, 3)), joint positions in v-order (n, nv; read on limited
        dofs), per-foot mu (n, F) and Coulomb friction bounds in v-order (n, nv, N*m or N)."""
        n, nv, dt = v_free.shape[0], self.model.nv, self.dt
        c = 3 * self.n_feet
        env = np.arange(self.previous.shape[0])[ids]
        contact = np.matmul(self._to_contact_point, foot_jacobian).reshape(n, c, nv)
        phi = foot_centre[:, :, 2] - self.radius_m
        if self.ground_height is not None:
            phi -= self.ground_height(foot_centre[:, :, :2], env)
        # g over the full layout: the rows' velocities under v_free, plus their biases (unscaled here).
        g = np.empty((n, self.rows))
        g[:, :c] = np.matmul(contact, v_free[:, :, None])[:, :, 0]
        contact *= self.row_scale[:c, None]
        in_play = np.empty((n, self.rows), dtype=bool)
        in_play[:, :c] = np.repeat(phi + dt * g[:, 2:c:3] < self.margin_m, 3, axis=1)
        # phi / dt when phi >= 0, phi / tau when phi < 0: the larger of the two, as tau >= dt.
        g[:, 2:c:3] += np.maximum(phi / dt, phi / self.tau)
        g[:, c : c + nv] = v_free
        g[:, c + nv : c + 2 * nv] = v_free + (joint_pos_v - self._lower) / dt
        g[:, c + 2 * nv :] = (self._upper - joint_pos_v) / dt - v_free
        in_play[:, c : c + nv] = friction_bound > 0.0
        # A limit row's g is (distance to the limit after a free step) / dt: in reach below the speed.
        in_play[:, c + nv :] = g[:, c + nv :] < self._reach_speed
        g *= self.row_scale
        packed = np.packbits(in_play, axis=1)
        groups: dict[bytes, list[int]] = {}
        for k in range(n):
            groups.setdefault(packed[k].tobytes(), []).append(k)
        impulse = np.zeros((n, self.rows))
        generalized = np.zeros((n, nv))
        converged = np.ones(n, dtype=bool)
        iterations = np.zeros(n, dtype=np.int64)
        for key, members in groups.items():
            problem = self._problems.get(key)
            if problem is None:
                problem = self._problems[key] = _Problem(self, in_play[members[0]])
            rows = problem.rows
            if rows.size == 0:
                continue
            every = len(members) == n
            members = slice(None) if every else np.asarray(members)
            size = n if every else len(members)
            n_contact = problem.contact_rows.size
            J = np.empty((size, rows.size, nv))
            J[:, :n_contact] = contact[members][:, problem.contact_rows]
            J[:, n_contact:] = problem.selection
            JT = J.transpose(0, 2, 1)
            G = np.matmul(np.matmul(J, inverse_inertia[members]), JT)
            if self.normal_compliance_m_per_n:
                normal = np.arange(2, n_contact, 3)
                G[:, normal, normal] += self._normal_compliance[problem.feet]
            g_rows = g[members][:, rows]
            guess = self.previous[env[members]][:, rows]
            mu_feet = mu[members][:, problem.feet]
            # The box on the scaled impulse lambda / s.
            bound = friction_bound[members][:, problem.friction_dofs] / problem.friction_scale
            lam = np.zeros((size, rows.size))
            ok = np.ones(size, dtype=bool)
            its = np.zeros(size, dtype=np.int64)
            envs = env[members].tolist()
            for m in range(size):
                problem.configure(self.model, self.data, mu_feet[m], bound[m])
                ok[m], its[m] = self._solve_one(G[m], g_rows[m], problem, guess[m], lam[m], envs[m])
            if every:
                impulse[:, rows] = lam
            else:
                impulse[np.ix_(members, rows)] = lam
            generalized[members] = np.matmul(JT, lam[:, :, None])[:, :, 0]
            converged[members], iterations[members] = ok, its
        self.previous[ids] = impulse  # scaled: the next step's warm start
        v_next = v_free + np.matmul(inverse_inertia, generalized[:, :, None])[:, :, 0]
        impulse *= self.row_scale
        return StepImpulses(
            v_next, impulse[:, 2:c:3], impulse[:, c + nv : c + 2 * nv], impulse[:, c + 2 * nv :], converged, iterations
        )

    def _solve_one(
        self, G: np.ndarray, g: np.ndarray, problem: _Problem, guess: np.ndarray, out: np.ndarray, env: int
    ) -> tuple[bool, int]:
        """Solve one environment's (scaled) problem into ``out`` (its impulses; left at zero when no
        answer is finite), each solver of ``_stages`` from the same warm start until one converges.
        Returns (converged, iterations summed over the solvers tried)."""
        delassus = pin.DelassusOperatorDense(G)
        iterations, lam = 0, None
        for solver, settings, result in self._stages(env):
            result.setConstraintImpulseGuess(guess)
            try:
                solved = solver.solve(delassus, g, problem.models, problem.datas, settings, result)
            except (RuntimeError, ValueError):  # a non-finite problem: counted as unconverged
                return False, iterations + settings.max_iterations + 1
            its = int(result.iterations)
            iterations += its
            candidate = result.retrieveConstraintImpulses()
            if not math.isfinite(candidate @ candidate):
                continue
            lam = candidate
            if bool(solved) and bool(result.converged):
                out[:] = lam
                if self.solver_name == "auto":
                    # ADMM again next step only while it stays quick (a body at rest); PGS otherwise.
                    self.prefer_admm[env] = solver is self._admm[0] and its <= ADMM_KEEP_ITERATIONS
                return True, iterations
        if lam is not None:
            out[:] = lam  # the last finite iterate, reported unconverged
        return False, iterations
