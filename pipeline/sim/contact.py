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
