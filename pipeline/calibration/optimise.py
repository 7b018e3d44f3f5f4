"""Least squares of the physical parameters over a Shooting's windows (``fit``), their intervals
and the directions the logs do not determine (``uncertainty``).

The optimiser is ``mujoco.minimize.least_squares`` (numpy only; a box-bounded Levenberg-Marquardt):
``mujoco.sysid`` also ships in mujoco 4.0.1 but imports scipy, absl and colorama, none of which this
project installs, so it cannot be imported here. It sees the reduced residual of ``free_starts``
(the windows' starts solved for every x) and its projected Jacobian.

Uncertainty: covariance = s^2 (J^T J)^-1 at the optimum (s^2 = residual sum of squares /
(m - n - the starts' unknowns)), 95 % intervals +-1.96 sigma. It assumes independent residuals; model errors the parameters cannot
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
from tqdm import tqdm

from pipeline.calibration.fit import FD_STEP, Parameter, Shooting, bounds_of
from pipeline.calibration.free_starts import FreeStarts

SINGULAR_RATIO = 1e-3
"""A column-normalised Jacobian singular value below this fraction of the largest is a direction the
logs cannot identify."""


@dataclass
class FitResult:
    x: np.ndarray
    delay: int
    cost: float
    """Sum of squared weighted residuals at the optimum (data only, no prior; the starts solved)."""
    jacobian: np.ndarray
    """(m, n) of the reduced data residual at the optimum (the starts' directions projected out)."""
    residual: np.ndarray
    iterations: int
    delay_costs: dict[int, float]
    """Cost at nominal parameters per candidate delay (how the delay was chosen)."""
    nuisance: int = 0
    """Unknowns solved beside x (the windows' start states): degrees of freedom the residual lost."""


def fit(
    shooting: Shooting, robot, params: list[Parameter], max_delay: int, max_iter: int, progress: bool = False
) -> FitResult:
    """Least squares over the parameters, the delay chosen first at nominal, then checked at the optimum;
    ``progress``: a bar of Levenberg-Marquardt iterations (a Panda fit takes minutes)."""
    objective = FreeStarts(shooting, robot, params)
    bar = tqdm(desc=f"calibrate {robot.name}", unit="it", disable=not progress)

    def tick(trace) -> None:
        bar.update(1)
        bar.set_postfix(cost=f"{2 * trace[-1].objective:.4g}", delay=delay)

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
            jacobian=lambda z, _r, d=delay: objective.jacobian_with_prior(z, d),
            eps=FD_STEP,
            max_iter=max_iter,
            verbose=0,
            x_scale="jac",
            iter_callback=tick,
        )
        iterations += len(trace)
        here = objective.cost(x, delay)
        neighbours = {d: objective.cost(x, d) for d in (delay - 1, delay + 1) if 0 <= d <= max_delay}
        better = [d for d, c in neighbours.items() if c < here]
        if not better:
            break
        delay = min(better, key=neighbours.get)
    bar.close()
    r = objective.data(x, delay)
    jac = objective.jacobian(x, delay)
    return FitResult(x, delay, float(np.sum(r**2)), jac, r[:, 0], iterations, costs, objective.nuisance)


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
    s2 = result.cost / max(m - n - result.nuisance, 1)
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
