"""Fit engine-neutral physical parameters to joint logs, with MuJoCo (through the Simulator
interface) as the model.

The problem is multiple shooting: every run is cut into short windows (``horizon_rows`` control
steps), each re-initialised from the *measured* state at its first row (a local cubic over it and
its neighbours: ``smoothed_start``) and driven by the logged commands, so a model error shows as a
window's short drift rather than as one long divergence that no gradient can follow. The residual
is every predicted position and velocity minus the measured one, divided by that channel's spread
over the training runs (unitless, so joints and units weigh alike). All windows of every parameter
set of a finite-difference Jacobian run as one ``mujoco.batch`` of (1 + n) x windows simulations,
stepped one physics step at a time so that each window keeps the physics-step schedule of its own log
rows (``round(period / timestep)`` steps per row: irregular control periods are followed, not
assumed).

The optimiser is ``mujoco.minimize.least_squares`` (numpy only; a box-bounded Levenberg-Marquardt):
``mujoco.sysid`` also ships in mujoco 4.0.1 but imports scipy, absl and colorama, none of which this
project installs, so it cannot be imported here. Parameters live in a scaled space
(value = neutral + x * unit) so that one finite-difference step suits every one of them.

Uncertainty: covariance = s^2 (J^T J)^-1 at the optimum (s^2 = residual sum of squares / (m - n)),
95 % intervals +-1.96 sigma. It assumes independent residuals; model errors the parameters cannot
express (a payload, stiction, motor lag) are correlated in time, so the intervals are optimistic
there -- calibrate scores their coverage against a known truth. A direction of the column-normalised
Jacobian whose singular value is below ``SINGULAR_RATIO`` of the largest is a combination the logs
do not determine: its parameters are named in a warning.

Latency: the command a robot applies can be ``delay`` control steps old (the proxy's latency_steps).
Delay is not a PhysicsParams field (it is a loop term); it is chosen as the integer 0..max_delay
with the least cost and reported beside the parameters.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from mujoco import minimize

from pipeline.calibration.logs import Run
from pipeline.sim import JointState, make_simulator
from randomization import ParamBatch, PhysicsParams
from randomization.params import NEUTRAL

LAG = "motor_time_constant_s"
LAG_BOUNDS_S = (0.0, 0.05)
PRIOR = 1e-3
"""Weight of a weak prior pulling every scaled parameter towards nominal (residual rows PRIOR x x;
0.03 biased a weakly determined pole mass by 8 % on noise-free logs, 1e-3 does not):
negligible where the logs constrain a parameter, it picks nominal along directions they do not
(a cart's mass against its slider's armature) instead of an arbitrary point of a flat valley."""
ARMATURE_PRIOR = 0.1
"""The prior's weight on armature (100x PRIOR): armature only adds to its joint's own inertia, which
a link's mass can do as well (a cart on a slider: exactly, the two are one number), and with the weak
prior the cart-pole fit ran along that valley to the cart mass's bound (0.5 + 0.6 kg of armature for
the true 1.1 kg). At 0.1 the valley's minimum puts nearly all of the sum into the mass (1.097, truth
1.1); where the logs do fix an armature it still moves (the Panda's wrist, 0.003 kg·m² on an effective
0.005, came back 0.0026 from torque logs)."""
GROUPS = {
    "mass": "link_mass_scale",
    "com": "link_com_offset_m",
    "inertia": "link_inertia_scale",
    "damping": "joint_damping_delta",
    "friction": "joint_friction_delta",
    "armature": "joint_armature_delta",
    "pd_gain": "pd_gain_scale",
    "lag": LAG,
}
"""Fit groups (the calibrate CLI's --fit names) -> the PhysicsParams field each fills (``com``: three
offsets per link; ``lag``: the motor's first-order time constant, a proxy term no PhysicsParams field
holds; torque-driven robots only -- torque robots and a PD robot's torque logs -- where a lag of the
command is the lag of the torque; on a PD's torque it is not expressible, see ``logs.driven_robot``)."""
DEFAULT_GROUPS = tuple(GROUPS)
SCALE_BOUNDS = (0.5, 2.0)
"""Bounds of fitted mass and inertia scales."""
GAIN_BOUNDS = (0.5, 1.5)
COM_BOUND_M = 0.02
"""Largest fitted COM offset per axis (m); unit COM_BOUND_M / 10. Gravity torques hold a link's first
moment m (c + offset), so without the offsets a fit of an arm's masses absorbs the profile's 5 mm
COM shifts (7-17 % of the Panda's link COM distances) into the masses."""
FD_STEP = 1e-3
"""Finite-difference step in the scaled space (a mass scale: 1e-4)."""
SINGULAR_RATIO = 1e-3
"""A column-normalised Jacobian singular value below this fraction of the largest is a direction the
logs cannot identify."""
WEIGHT_FLOOR = 1e-6
START_HALF_WIDTH_ROWS = 2
"""A window starts from a local cubic fit of the measured positions and velocities over its first
row +- this many rows (``smoothed_start``), not from the raw row. Why: each window's prediction is
driven by its start, so sensor noise there is noise in the *input* of the fit (errors in variables),
and least squares answers a noisy start with biased dissipation: friction and damping off, either
way joint by joint, so that predictions depend on their starts as the noise makes them seem to.
Measured on the Panda's torque logs (README, calibrate), adding one term at a time to a proxy world
of the physics terms only: white sensor noise alone (noise_scale 1.5: 3 mrad, 0.03 rad/s) moved the
big joints' friction -22, +59, -22, +40 % (7 of 7 within 1 % without it); the sensor bias,
quantisation, motor lag, stiction, payload and the finer timestep alone did not (within 6 %, joint
2's +23 % under bias the exception). The width trades that noise against the cubic's own
error (README: the table of half-widths 0, 2, 3, 4 on the moderate proxy's torque logs and on
noise-free ones): 2 (5 rows, 0.1 s at 50 Hz) cuts a sample's white noise to 0.7x and, on the Panda's
moderate logs, friction on joints 1-4 from -44, +117, -30, +46 % to -10, +66, -20, +30 % and the
inertial torque score from 0.46 % to 0.24 %, while on noise-free logs it costs at most 2.7 % of
friction (3 and 4 cost 11 % and 26 % there: the cubic's error on the excitation's fast components)."""


@dataclass(frozen=True)
class Parameter:
    """One fitted number: a PhysicsParams entry, value = neutral + x * unit within [lower, upper]."""

    group: str
    field: str
    name: str
    index: int
    """Column in the ParamBatch field's array (the link or joint)."""
    unit: float
    lower: float
    upper: float
    prior: float = PRIOR
    """Weight of the prior row of this parameter (PRIOR x x; ARMATURE_PRIOR for armature)."""
    axis: int = -1
    """The axis (0, 1, 2: x, y, z of the link frame) of a COM offset; -1 for scalar fields."""

    @property
    def column(self) -> tuple[int, ...]:
        """Where the value sits in one environment's row of the ParamBatch field."""
        return (self.index,) if self.axis < 0 else (self.index, self.axis)

    @property
    def neutral(self) -> float:
        return NEUTRAL.get(self.field, 0.0)

    @property
    def key(self) -> str:
        key = f"{self.field}.{self.name}" if self.name else self.field
        return key if self.axis < 0 else f"{key}.{'xyz'[self.axis]}"


def effective_inertia(robot) -> np.ndarray:
    """(J,) 1 / diag(M^-1) at the default pose (kg·m² or kg): what one joint's torque accelerates,
    from MuJoCo's forward dynamics at nominal (engine-neutral through the Simulator interface)."""
    sim = make_simulator("mujoco", robot, robot.n_joints + 1, threads=1)
    q = np.tile(np.array(robot.default_pose), (robot.n_joints + 1, 1))
    torque = np.zeros((robot.n_joints + 1, robot.n_joints))
    probe = 1.0
    torque[1:] = np.eye(robot.n_joints) * probe
    acc = sim.forward_dynamics(JointState(q, np.zeros_like(q)), torque)
    minv_diag = np.diag(acc[1:] - acc[0]) / probe
    sim.close()
    return 1.0 / np.maximum(minv_diag, 1e-12)


def parameters(robot, groups=DEFAULT_GROUPS) -> list[Parameter]:
    """The parameters of ``groups`` that act on ``robot``, with their units and bounds (module docstring).
    PD gains only for PD robots; bounds of deltas keep nominal + delta >= 0."""
    inertia = effective_inertia(robot)
    limits = dict(zip(robot.actuated, robot.torque_limit, strict=True))
    kd = dict(zip(robot.actuated, robot.kd, strict=True)) if robot.actuator_kind == "pd" else {}
    out = []
    for group in groups:
        field = GROUPS[group]
        if field in ("link_mass_scale", "link_inertia_scale"):
            out += [Parameter(group, field, n, i, 0.1, *SCALE_BOUNDS) for i, n in enumerate(robot.link_names)]
        elif field == "link_com_offset_m":
            bound = (COM_BOUND_M / 10, -COM_BOUND_M, COM_BOUND_M)
            out += [
                Parameter(group, field, n, i, *bound, axis=a) for i, n in enumerate(robot.link_names) for a in range(3)
            ]
        elif field == LAG:
            if robot.actuator_kind == "torque":
                out.append(Parameter(group, field, "", 0, LAG_BOUNDS_S[1] / 20, *LAG_BOUNDS_S))
        elif field == "pd_gain_scale":
            if robot.actuator_kind == "pd":
                out += [Parameter(group, field, n, i, 0.1, *GAIN_BOUNDS) for i, n in enumerate(robot.actuated)]
        else:
            for i, joint in enumerate(robot.joints):
                nominal = {"joint_damping_delta": joint.damping, "joint_friction_delta": joint.friction}.get(field, 0.0)
                upper = _delta_upper(field, inertia[i], limits.get(joint.name, 0.0), kd.get(joint.name, 0.0))
                prior = ARMATURE_PRIOR if field == "joint_armature_delta" else PRIOR
                out.append(Parameter(group, field, joint.name, i, upper / 20, -nominal, upper, prior))
    return out


def _delta_upper(field: str, inertia: float, torque_limit: float, kd: float) -> float:
    """Largest fitted delta: damping with a 0.2 s time constant (or a fifth of the PD's kd), friction
    accelerating the joint at 10 rad/s² (or 5 % of its torque limit), armature the joint's own inertia."""
    if field == "joint_damping_delta":
        return max(5.0 * inertia, 0.2 * kd, 0.1)
    if field == "joint_friction_delta":
        return max(10.0 * inertia, 0.05 * torque_limit, 0.05)
    return max(inertia, 0.01)


def to_batch(robot, params: list[Parameter], x: np.ndarray) -> tuple[ParamBatch, np.ndarray | None]:
    """(n, k) scaled values -> (a ParamBatch of k environments, the (k,) motor lag or None)."""
    k = x.shape[1]
    batch = ParamBatch.nominal(robot, k)
    arrays = {f: getattr(batch, f).copy() for f in batch.__dataclass_fields__}
    lag = None
    for row, p in enumerate(params):
        # Clipped: the optimiser's scaled steps can land a rounding error outside a bound of 0.
        value = np.clip(p.neutral + x[row] * p.unit, p.lower, p.upper)
        if p.field == LAG:
            lag = value
        else:
            arrays[p.field][(slice(None), *p.column)] = value
    return ParamBatch(**arrays), lag


def values(params: list[Parameter], x: np.ndarray) -> np.ndarray:
    """(n,) the parameters' values (scales, deltas, seconds) from scaled x (n,)."""
    return np.array([p.neutral + xi * p.unit for p, xi in zip(params, x, strict=True)])


def to_physics_params(params: list[Parameter], x: np.ndarray) -> PhysicsParams:
    """The fitted values (x (n,)) as named PhysicsParams, relative to nominal (the lag is not one)."""
    tables: dict[str, dict] = {}
    for p, v in zip(params, values(params, x), strict=True):
        if p.field == LAG:
            continue
        if p.axis >= 0:  # a COM offset: [x, y, z], axes not fitted left at 0
            offset = list(tables.setdefault(p.field, {}).get(p.name, (0.0, 0.0, 0.0)))
            offset[p.axis] = float(v)
            tables[p.field][p.name] = tuple(offset)
        else:
            tables.setdefault(p.field, {})[p.name] = float(v)
    return PhysicsParams(**tables)


def bounds_of(params: list[Parameter]) -> tuple[np.ndarray, np.ndarray]:
    lo = np.array([(p.lower - p.neutral) / p.unit for p in params])
    hi = np.array([(p.upper - p.neutral) / p.unit for p in params])
    return lo, hi


class Shooting:
    """The multiple-shooting windows of some runs, and their residual for any parameter sets."""

    def __init__(self, robot, runs: list[Run], horizon_rows: int, first_row: int, weights: np.ndarray, threads: int):
        self.robot = robot
        self.weights = weights
        """(2J,) 1 / spread of each position and velocity channel."""
        self.threads = threads
        h = robot.timestep_s
        self.runs = runs
        # Per run: the physics step of every row, and the row each physics step belongs to.
        self._row_steps = [np.rint((r.time_s - r.time_s[0]) / h).astype(np.int64) for r in runs]
        self._step_rows = [
            np.repeat(np.arange(r.rows - 1), np.diff(s)) for r, s in zip(runs, self._row_steps, strict=True)
        ]
        starts, sample_steps, measured = [], [], []
        for ri, run in enumerate(runs):
            steps_all = self._row_steps[ri]
            for s in range(first_row, run.rows - horizon_rows, horizon_rows):
                steps = steps_all[s : s + horizon_rows + 1] - steps_all[s]
                if np.any(np.diff(steps) < 1):
                    continue  # a period shorter than one physics step: nothing to simulate in it
                starts.append((ri, s))
                sample_steps.append(steps[1:])
                measured.append(
                    np.concatenate([run.q[s + 1 : s + horizon_rows + 1], run.qd[s + 1 : s + horizon_rows + 1]], 1)
                )
        self.starts = starts
        self.windows = len(starts)
        self.sample_steps = np.array(sample_steps).reshape(self.windows, horizon_rows)
        """(W, L): physics steps after the window's start at which each of its rows is measured."""
        self.length = int(self.sample_steps.max(initial=0))
        self.measured = np.array(measured).reshape(self.windows, horizon_rows, -1)  # (W, L, 2J)
        first = [smoothed_start(runs[ri], s) for ri, s in starts]
        self.start_q = np.array([q for q, _ in first]).reshape(self.windows, robot.n_joints)
        self.start_qd = np.array([qd for _, qd in first]).reshape(self.windows, robot.n_joints)
        """(W, J) each window's initial positions and velocities (``smoothed_start``)."""
        self._sims: dict[int, object] = {}

    @property
    def size(self) -> int:
        return int(self.measured.size)

    def commands(self, delay: int, lag_s: np.ndarray | None) -> np.ndarray:
        """(k, W, K, A) the command each physics step applies: the one logged ``delay`` rows earlier,
        through a first-order lag of time constant lag_s (k,) (torque robots; None: no lag, k = 1)."""
        lags = np.zeros(1) if lag_s is None else np.asarray(lag_s, dtype=float)
        out = np.empty((len(lags), self.windows, self.length, len(self.robot.actuated)))
        per_run = [self._applied(ri, delay, lags) for ri in range(len(self.runs))]
        for w, (ri, s) in enumerate(self.starts):
            first = self._row_steps[ri][s]
            seq = per_run[ri][:, first : first + self.length]
            out[:, w, : seq.shape[1]] = seq
            out[:, w, seq.shape[1] :] = seq[:, -1:]
        return out

    def _applied(self, ri: int, delay: int, lags: np.ndarray) -> np.ndarray:
        """(k, steps, A) a whole run's applied command per physics step, lagged from rest (0) as the motor starts."""
        command = self.runs[ri].command[np.maximum(self._step_rows[ri] - delay, 0)]
        if not np.any(lags > 0):
            return np.broadcast_to(command, (len(lags), *command.shape))
        alpha = (self.robot.timestep_s / (lags + self.robot.timestep_s))[:, None]
        out = np.empty((len(lags), *command.shape))
        motor = np.zeros((len(lags), command.shape[1]))
        for k in range(len(command)):
            motor += alpha * (command[k] - motor)
            out[:, k] = motor
        return out

    def predict(self, batch: ParamBatch, delay: int, lag_s: np.ndarray | None = None) -> np.ndarray:
        """(k, W, L, 2J) predicted positions and velocities at every window's rows, k = batch's
        environments / parameter sets."""
        k, w = batch.num_envs, self.windows
        n = k * w
        sim = self._sims.get(n) or self._sims.setdefault(
            n, make_simulator("mujoco", self.robot, n, threads=self.threads)
        )
        sim.set_params(_repeat(batch, w))
        sim.reset(JointState(np.tile(self.start_q, (k, 1)), np.tile(self.start_qd, (k, 1))))
        commands = np.broadcast_to(self.commands(delay, lag_s), (k, w, self.length, len(self.robot.actuated)))
        commands = commands.reshape(n, self.length, -1)
        out = np.full((k, w, self.sample_steps.shape[1], 2 * self.robot.n_joints), np.nan)
        taken = {int(s): np.nonzero(self.sample_steps == s) for s in np.unique(self.sample_steps)}
        for step in range(self.length):
            sim.step(commands[:, step], 1)
            if step + 1 in taken:
                wins, rows = taken[step + 1]
                state = sim.state()
                both = np.concatenate([state.joint_pos, state.joint_vel], 1).reshape(k, w, -1)
                out[:, wins, rows] = both[:, wins]
        return out

    def residual(self, batch: ParamBatch, delay: int, lag_s: np.ndarray | None = None) -> np.ndarray:
        """(m, k) weighted prediction errors; a diverged simulation counts as a large error."""
        pred = self.predict(batch, delay, lag_s)
        r = (pred - self.measured[None]) * self.weights
        r = np.where(np.isfinite(r), r, 1e3)
        return r.reshape(r.shape[0], -1).T.copy()

    def close(self) -> None:
        for sim in self._sims.values():
            sim.close()
        self._sims.clear()


def smoothed_start(run: Run, row: int, half_width: int = START_HALF_WIDTH_ROWS) -> tuple[np.ndarray, np.ndarray]:
    """(q, qd) at ``row`` of ``run``: each measured channel's least-squares cubic in time over the
    rows within ``half_width`` of it (fewer on the side of a run's end), evaluated at the row's time.
    Irregular periods are followed (the fit is in the logged times)."""
    lo, hi = max(0, row - half_width), min(run.rows, row + half_width + 1)
    if hi - lo < 4:
        return run.q[row].copy(), run.qd[row].copy()
    t = run.time_s[lo:hi] - run.time_s[row]
    basis = np.vander(t, 4, increasing=True)  # 1, t, t^2, t^3
    coef, *_ = np.linalg.lstsq(basis, np.concatenate([run.q[lo:hi], run.qd[lo:hi]], 1), rcond=None)
    q, qd = np.split(coef[0], 2)  # the value at t = 0
    return q, qd


def _repeat(batch: ParamBatch, times: int) -> ParamBatch:
    """Each environment of ``batch`` repeated ``times`` times in a row (environment-major)."""
    return ParamBatch(**{f: np.repeat(getattr(batch, f), times, axis=0) for f in batch.__dataclass_fields__})


def channel_weights(runs: list[Run]) -> np.ndarray:
    """(2J,) 1 / standard deviation of each measured position and velocity channel over ``runs``."""
    both = np.concatenate([np.concatenate([r.q, r.qd], 1) for r in runs])
    return 1.0 / np.maximum(both.std(axis=0), WEIGHT_FLOOR)


@dataclass
class FitResult:
    x: np.ndarray
    delay: int
    cost: float
    """Sum of squared weighted residuals at the optimum (data only, no prior)."""
    jacobian: np.ndarray
    """(m, n) of the data residual at the optimum."""
    residual: np.ndarray
    iterations: int
    delay_costs: dict[int, float]
    """Cost at nominal parameters per candidate delay (how the delay was chosen)."""


class Objective:
    """The data residual of a Shooting for scaled parameters, with or without the prior rows."""

    def __init__(self, shooting: Shooting, robot, params: list[Parameter]):
        self.shooting, self.robot, self.params = shooting, robot, params
        self.prior = np.array([p.prior for p in params])[:, None]

    def data(self, x: np.ndarray, delay: int) -> np.ndarray:
        batch, lag = to_batch(self.robot, self.params, x.reshape(len(self.params), -1))
        return self.shooting.residual(batch, delay, lag)

    def with_prior(self, x: np.ndarray, delay: int) -> np.ndarray:
        return np.concatenate([self.data(x, delay), self.prior * x.reshape(len(self.params), -1)])

    def cost(self, x: np.ndarray, delay: int) -> float:
        return _cost(self.data(x[:, None], delay))


def fit(shooting: Shooting, robot, params: list[Parameter], max_delay: int, max_iter: int) -> FitResult:
    """Least squares over the parameters, the delay chosen first at nominal, then checked at the optimum."""
    objective = Objective(shooting, robot, params)
    lo, hi = bounds_of(params)
    x = np.clip(np.zeros(len(params)), lo, hi)
    costs = {d: objective.cost(x, d) for d in range(max_delay + 1)}
    delay = min(costs, key=costs.get)
    iterations = 0
    for _ in range(3):  # refit while a neighbouring delay fits the optimum better
        x, trace = minimize.least_squares(
            x,
            lambda z, d=delay: objective.with_prior(z, d),
            bounds=(lo, hi),
            eps=FD_STEP,
            max_iter=max_iter,
            verbose=0,
            x_scale="jac",
        )
        iterations += len(trace)
        here = objective.cost(x, delay)
        neighbours = {d: objective.cost(x, d) for d in (delay - 1, delay + 1) if 0 <= d <= max_delay}
        better = [d for d, c in neighbours.items() if c < here]
        if not better:
            break
        delay = min(better, key=neighbours.get)
    r = objective.data(x[:, None], delay)
    bounds = [lo[:, None], hi[:, None]]
    jac, _ = minimize.jacobian_fd(lambda z: objective.data(z, delay), x[:, None], r, np.float64(FD_STEP), 0, bounds)
    return FitResult(x, delay, _cost(r), jac, r[:, 0], iterations, costs)


def _cost(r: np.ndarray) -> float:
    return float(np.sum(r[:, 0] ** 2))


@dataclass(frozen=True)
class Uncertainty:
    sigma_x: np.ndarray
    """(n,) standard deviation of each scaled parameter (inf where unidentifiable)."""
    weak: list[list[int]]
    """Per near-singular direction: the parameters (indices) that carry it."""
    singular_ratios: np.ndarray


def uncertainty(result: FitResult) -> Uncertainty:
    """covariance = s^2 (J^T J)^-1 (pseudo-inverse over the identifiable directions), and the
    near-singular directions of the column-normalised Jacobian (module docstring)."""
    jac = result.jacobian
    m, n = jac.shape
    s2 = result.cost / max(m - n, 1)
    norms = np.linalg.norm(jac, axis=0)
    scaled = jac / np.maximum(norms, 1e-300)
    _, sv, vt = np.linalg.svd(scaled, full_matrices=False)
    ratios = sv / sv[0] if sv[0] > 0 else np.zeros_like(sv)
    weak = []
    for i in np.flatnonzero(ratios < SINGULAR_RATIO):
        weak.append([int(j) for j in np.flatnonzero(np.abs(vt[i]) > 0.3)] or [int(np.argmax(np.abs(vt[i])))])
    keep = ratios >= SINGULAR_RATIO
    inv = (vt[keep].T / sv[keep] ** 2) @ vt[keep]  # (scaled^T scaled)^+
    sigma = np.full(n, np.inf)
    moved = norms > 0  # a parameter no residual depends on has no interval at all
    sigma[moved] = np.sqrt(np.maximum(s2 * np.diag(inv)[moved], 0)) / norms[moved]
    for group in weak:
        sigma[group] = np.inf
    return Uncertainty(sigma, weak, ratios)
