"""The model of calibrate's fit: the joint logs' multiple-shooting windows simulated in MuJoCo
(through the Simulator interface) for given engine-neutral physical parameters, and those parameters.

The problem is multiple shooting: every run is cut into short windows (``horizon_rows`` control
steps), each started from a state near the measured one at its first row (the fit solves it:
``free_starts``; the held-out evaluation takes a local cubic of the measured rows around it:
``smoothed_start``) and driven by the logged commands, so a model error shows as a
window's short drift rather than as one long divergence that no gradient can follow. The residual
is every predicted position and velocity minus the measured one, divided by that channel's spread
over the training runs (unitless, so joints and units weigh alike). All windows of every parameter
set of a finite-difference Jacobian run as one ``mujoco.batch`` of (1 + n) x windows simulations,
stepped one physics step at a time so that each window keeps the physics-step schedule of its own log
rows (``round(period / timestep)`` steps per row: irregular control periods are followed, not
assumed).

The fit itself (the windows' starts solved as unknowns of their own, the optimiser, the intervals,
the delay) is ``optimise``; ``free_starts`` holds the starts. Parameters live in a scaled space
(value = neutral + x * unit) so that one finite-difference step suits every one of them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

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
WEIGHT_FLOOR = 1e-6
DIVERGED = 1e3
"""The weighted residual of a diverged simulation's sample."""
START_HALF_WIDTH_ROWS = 2
"""Where a window's start is first put: a local cubic fit of the measured positions and velocities
over its first row +- this many rows (``smoothed_start``), not the raw row. The fit then solves each
start (``free_starts``); the held-out windows start from it as it is. Why not the raw row: each
window's prediction is driven by its start, so sensor noise there is noise in the *input* of the fit
(errors in variables), and least squares answers a noisy start with biased dissipation: friction and
damping off, either way joint by joint (Panda torque logs, a proxy world of the physics terms plus
white sensor noise: joints 1-4 -22, +59, -22, +40 %, no interval covering the truth; 7 of 7 within 1 %
without the noise). The width trades that noise against the cubic's own error (README: half-widths
0, 2, 3, 4 on the moderate proxy's torque logs and on noise-free ones): 2 (5 rows, 0.1 s at 50 Hz)
cuts a sample's white noise to 0.7x while on noise-free logs it costs at most 2.7 % of friction (3
and 4 cost 11 % and 26 % there: the cubic's error on the excitation's fast components). As the first
guess of the solved starts it only needs to be near: one Gauss-Newton step from it converges on
smooth windows (tests/calibration/test_free_starts.py)."""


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

    def predict(
        self, batch: ParamBatch, delay: int, lag_s: np.ndarray | None = None, start: np.ndarray | None = None
    ) -> np.ndarray:
        """(k, W, L, 2J) predicted positions and velocities at every window's rows, k = batch's
        environments / parameter sets; each window from ``start`` ((W, 2J) or (k, W, 2J): positions
        then velocities; None: the smoothed measured ``start_q``, ``start_qd``)."""
        k, w = batch.num_envs, self.windows
        n = k * w
        sim = self._sims.get(n) or self._sims.setdefault(
            n, make_simulator("mujoco", self.robot, n, threads=self.threads)
        )
        sim.set_params(_repeat(batch, w))
        if start is None:
            start = np.concatenate([self.start_q, self.start_qd], 1)
        nj = self.robot.n_joints
        start = np.broadcast_to(start, (k, w, 2 * nj)).reshape(n, 2 * nj)
        sim.reset(JointState(start[:, :nj].copy(), start[:, nj:].copy()))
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

    def errors(
        self, batch: ParamBatch, delay: int, lag_s: np.ndarray | None = None, start: np.ndarray | None = None
    ) -> np.ndarray:
        """(k, W, L, 2J) weighted prediction errors (``predict``'s arguments); a diverged simulation's
        sample counts as DIVERGED."""
        r = (self.predict(batch, delay, lag_s, start) - self.measured[None]) * self.weights
        return np.where(np.isfinite(r), r, DIVERGED)

    def residual(
        self, batch: ParamBatch, delay: int, lag_s: np.ndarray | None = None, start: np.ndarray | None = None
    ) -> np.ndarray:
        """(m, k) the weighted prediction errors, one column per parameter set."""
        r = self.errors(batch, delay, lag_s, start)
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


class Objective:
    """The residual of a Shooting for scaled parameters x (n, k), every window from its smoothed
    measured start (the held-out evaluation; the fit solves the starts: ``free_starts``)."""

    def __init__(self, shooting: Shooting, robot, params: list[Parameter]):
        self.shooting, self.robot, self.params = shooting, robot, params

    def data(self, x: np.ndarray, delay: int) -> np.ndarray:
        batch, lag = to_batch(self.robot, self.params, x.reshape(len(self.params), -1))
        return self.shooting.residual(batch, delay, lag)
