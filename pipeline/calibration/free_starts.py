"""Every multiple-shooting window's start state as an unknown of the fit (variable projection).

Why: a window's prediction is driven by its start, and a measured start carries the sensor's noise:
noise in the *input* of the fit (errors in variables), which least squares answers with biased
dissipation (README, calibrate: white sensor noise alone moved the Panda's friction by -22..+59 %).
A smoothed start (``fit.smoothed_start``) only cuts that noise to ~0.7x and costs the cubic's own
error. Here each window's start (q, qd) is an unknown of its own, tied to the measured start row by
a residual row weighted like every other sample: the start is estimated from all L + 1 rows of its
window, as the physical parameters are.

The 2J x W start unknowns are not handed to the optimiser (a Panda fit has ~200 windows: 2800 of
them beside 57 physical parameters). A window's start touches that window's residuals only, so for
given physical parameters x the starts are W independent 2J-dimensional least-squares problems,
solved together by Gauss-Newton in one ``mujoco.batch`` (the start's Jacobian by finite differences:
2J perturbed copies of every window). The optimiser sees the reduced residual r(x, s*(x)) and a
Jacobian with the starts' directions projected out window by window,
J = (I - J_s J_s^+) J_x (Kaufman's variable projection). Its J^T J is the Schur complement of the
joint problem, so the covariance of x from it accounts for the starts being estimated too.

Measured (README, calibrate: Panda torque logs, a proxy world of the physics terms plus white sensor
noise): with raw starts the big joints' friction was off by -22..+59 % and none of their intervals
covered the truth; with the starts solved it is off by -43..+27 % and every interval of friction,
damping and lag covers it (15 of 15, from 7): the error left is the logs' information, and the
intervals now say so. The cost: 5x (Panda) to 6x (cart-pole) the fit time of fixed starts.
"""

from __future__ import annotations

import numpy as np
from mujoco import minimize

from pipeline.calibration.fit import DIVERGED, FD_STEP, Parameter, Shooting, bounds_of, to_batch

START_ITERATIONS = 2
"""Gauss-Newton iterations of the starts per residual evaluation, from the smoothed measured start.
Windows without friction are linear enough in their start that one step converges (the cart-pole's
10-row windows: the cost after 1 step equals that after 6 to 1e-6); with Coulomb friction a window
kinks in its start velocity (stick-slip) and the steps are damped: 2 iterations came within 0.3 % of
the cost after 8. Fixed, not adaptive, so that the reduced residual is one deterministic function of x."""
START_FD = 1e-3
"""Finite-difference step of a start component, as a fraction of its channel's spread."""
START_STEP_LIMIT = 1.0
"""Largest Gauss-Newton step of a start component per iteration, as a fraction of its channel's
spread (a window that diverges in a perturbed copy must not throw its start away)."""


class FreeStarts:
    """The fit's residual with every window's start solved for (module docstring): the windows'
    rows are the start row (the start state minus the measured start row) then the L predicted rows,
    each weighted by the channel weights."""

    def __init__(self, shooting: Shooting, robot, params: list[Parameter]):
        self.shooting, self.robot, self.params = shooting, robot, params
        self.prior = np.array([p.prior for p in params])[:, None]
        self.bounds = [b[:, None] for b in bounds_of(params)]
        runs = shooting.runs
        self.measured_start = np.array(
            [np.concatenate([runs[ri].q[s], runs[ri].qd[s]]) for ri, s in shooting.starts]
        ).reshape(shooting.windows, 2 * robot.n_joints)
        self.initial = np.concatenate([shooting.start_q, shooting.start_qd], 1)
        """(W, 2J) where the starts' Gauss-Newton begins: the smoothed measured starts."""
        self._fd = START_FD / shooting.weights
        self._solved: tuple[bytes, int, np.ndarray] | None = None

    @property
    def nuisance(self) -> int:
        """How many unknowns the fit solves beside x (for the residual's degrees of freedom)."""
        return int(self.initial.size)

    def _windows(self, x: np.ndarray, delay: int, start: np.ndarray) -> np.ndarray:
        """(k, W, (L + 1) 2J) weighted residual rows of every window, for x (n, k) and starts (W, 2J)
        or (k, W, 2J)."""
        sh = self.shooting
        batch, lag = to_batch(self.robot, self.params, x)
        rows = sh.errors(batch, delay, lag, start)
        first = np.broadcast_to((start - self.measured_start) * sh.weights, (x.shape[1], *self.initial.shape))
        return np.concatenate([first[:, :, None], rows], 2).reshape(x.shape[1], sh.windows, -1)

    def _linearised(self, x: np.ndarray, delay: int, start: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(W, R) residual rows at ``start`` and (W, R, 2J) their Jacobian in the start, x (n,)."""
        nc = start.shape[1]
        starts = np.broadcast_to(start, (nc + 1, *start.shape)).copy()
        starts[1:] += np.eye(nc)[:, None, :] * self._fd[:, None, None]
        r = self._windows(np.repeat(x[:, None], nc + 1, 1), delay, starts)
        jac = (r[1:] - r[:1]) / self._fd[:, None, None]
        # A sample that diverged in a perturbed copy or at the start says nothing about the slope.
        jac[(r[1:] == DIVERGED) | (r[:1] == DIVERGED)] = 0.0
        return r[0], np.moveaxis(jac, 0, 2)

    def solve(self, x: np.ndarray, delay: int) -> np.ndarray:
        """(W, 2J) the starts that fit the logs best for x (n,): START_ITERATIONS damped Gauss-Newton
        steps per window, each kept only where it lowers that window's cost (Coulomb friction makes a
        window's rows kink in its start velocity, where a full step can overshoot)."""
        start = self.initial.copy()
        limit = START_STEP_LIMIT / self.shooting.weights
        scale = np.ones((len(start), 1))
        r, js = self._linearised(x, delay, start)
        cost = np.sum(r**2, axis=1)
        for it in range(START_ITERATIONS):
            step = -np.linalg.solve(_gram(js), np.einsum("wrc,wr->wc", js, r)[..., None])[..., 0]
            trial = start + np.clip(step * scale, -limit, limit)
            trial_cost = np.sum(self._windows(x[:, None], delay, trial)[0] ** 2, axis=1)
            better = trial_cost < cost
            start[better] = trial[better]
            scale = np.where(better, np.minimum(2 * scale[:, 0], 1.0), scale[:, 0] / 4)[:, None]
            if it + 1 < START_ITERATIONS:
                r, js = self._linearised(x, delay, start)
                cost = np.sum(r**2, axis=1)
        return start

    def _start(self, x: np.ndarray, delay: int) -> np.ndarray:
        key = x.tobytes()
        if self._solved is None or self._solved[:2] != (key, delay):
            self._solved = (key, delay, self.solve(x, delay))
        return self._solved[2]

    def data(self, x: np.ndarray, delay: int) -> np.ndarray:
        """(m, 1) the reduced residual (starts solved) at x (n,) or (n, 1)."""
        x = x.reshape(-1)
        return self._windows(x[:, None], delay, self._start(x, delay)).reshape(-1, 1)

    def cost(self, x: np.ndarray, delay: int) -> float:
        return float(np.sum(self.data(x, delay) ** 2))

    def jacobian(self, x: np.ndarray, delay: int) -> np.ndarray:
        """(m, n) the reduced residual's Jacobian in x: finite differences at the solved starts, the
        starts' directions projected out per window (module docstring)."""
        x = x.reshape(-1)
        start = self._start(x, delay)
        r, js = self._linearised(x, delay, start)
        windows, rows = r.shape

        def at_start(z):
            return self._windows(z, delay, start).reshape(z.shape[1], -1).T

        jx, _ = minimize.jacobian_fd(at_start, x[:, None], r.reshape(-1, 1), np.float64(FD_STEP), 0, self.bounds)
        jx = jx.reshape(windows, rows, -1)
        coef = np.linalg.solve(_gram(js), np.einsum("wrc,wrn->wcn", js, jx))
        return (jx - np.einsum("wrc,wcn->wrn", js, coef)).reshape(windows * rows, -1)

    def with_prior(self, x: np.ndarray, delay: int) -> np.ndarray:
        return np.concatenate([self.data(x, delay), self.prior * x.reshape(-1, 1)])

    def jacobian_with_prior(self, x: np.ndarray, delay: int) -> np.ndarray:
        return np.concatenate([self.jacobian(x, delay), np.diag(self.prior[:, 0])])


def _gram(js: np.ndarray) -> np.ndarray:
    """(W, 2J, 2J) J_s^T J_s per window (positive definite: the start rows hold the weights)."""
    return np.einsum("wrc,wrd->wcd", js, js)
