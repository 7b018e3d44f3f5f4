"""The fit's windows start from states it solves for (``free_starts``): the starts it finds, and the
Jacobian the optimiser sees with them projected out."""

from __future__ import annotations

import numpy as np
import pytest

import robots
from pipeline.calibration import fit as F
from pipeline.calibration.free_starts import FreeStarts
from pipeline.calibration.logs import Run, read_logs
from pipeline.stages.record import record
from randomization.profiles import PROFILES

NOISE = (0.003, 0.03)
"""White sensor noise added to noise-free logs: rad (m) and rad/s (m/s), the moderate profile's."""
ROWS = 10


@pytest.fixture(scope="module")
def cartpole():
    return robots.load("cartpole")


@pytest.fixture(scope="module")
def exact_runs(tmp_path_factory, cartpole) -> list[Run]:
    """Noise-free logs of nominal MuJoCo: the model at x = 0 is their truth."""
    out = tmp_path_factory.mktemp("logs") / "exact"
    record(cartpole, PROFILES["nominal"], out, backend="mujoco", runs=1, heldout=0, duration_s=10.0, seed=1)
    return read_logs(out, cartpole).train


def _noisy(runs: list[Run], seed: int) -> list[Run]:
    rng = np.random.default_rng(seed)
    return [
        Run(
            r.name,
            r.time_s,
            r.command,
            r.q + rng.normal(0, NOISE[0], r.q.shape),
            r.qd + rng.normal(0, NOISE[1], r.qd.shape),
        )
        for r in runs
    ]


def _starts(shooting: F.Shooting, runs: list[Run]) -> np.ndarray:
    return np.array([np.concatenate([runs[ri].q[s], runs[ri].qd[s]]) for ri, s in shooting.starts])


def test_on_exact_logs_the_starts_are_the_measured_rows(cartpole, exact_runs):
    weights = F.channel_weights(exact_runs)
    shooting = F.Shooting(cartpole, exact_runs, ROWS, 0, weights, 1)
    starts = FreeStarts(shooting, cartpole, F.parameters(cartpole, ("friction",)))
    solved = starts.solve(np.zeros(2), 0)
    np.testing.assert_allclose(solved * weights, _starts(shooting, exact_runs) * weights, atol=1e-6)
    assert starts.cost(np.zeros(2), 0) < 1e-9
    shooting.close()


def test_the_solved_starts_are_nearer_the_truth_than_any_measured_row(cartpole, exact_runs):
    """Errors in variables: each window's start is estimated from its L + 1 rows, not read from one
    (raw) or five (smoothed) noisy rows."""
    noisy = _noisy(exact_runs, 0)
    weights = F.channel_weights(exact_runs)
    shooting = F.Shooting(cartpole, noisy, ROWS, 0, weights, 1)
    starts = FreeStarts(shooting, cartpole, F.parameters(cartpole, ("friction",)))
    truth = _starts(shooting, exact_runs)

    def rms(s):
        """Per channel (q slider, hinge, qd slider, hinge), in units of the noise."""
        return np.sqrt(np.mean(((s - truth) / np.array(NOISE).repeat(2)) ** 2, axis=0))

    raw, smoothed, solved = rms(_starts(shooting, noisy)), rms(starts.initial), rms(starts.solve(np.zeros(2), 0))
    # Measured (49 windows): raw 0.92-1.05, smoothed 0.60-0.64, solved 0.29-0.40 of the noise.
    assert np.all(raw == pytest.approx(1.0, abs=0.1))
    assert np.all(solved < 0.45 * raw) and np.all(solved < 0.7 * smoothed)
    # The velocities, which friction and damping are read from, at under 0.55x the smoothed start's error.
    assert np.all(solved[2:] < 0.55 * smoothed[2:])
    shooting.close()


def test_the_projected_jacobian_gives_the_reduced_costs_gradient(cartpole, exact_runs):
    """At solved starts the gradient of the reduced cost is J_x^T r (the starts' own gradient is 0), so
    the projected Jacobian's J^T r must match finite differences of the cost with the starts re-solved
    at every point. Masses and damping only: the cart-pole's nominal friction is 0 and a fitted one
    makes the reduced cost kink (stick-slip in a window's start velocity)."""
    noisy = _noisy(exact_runs, 1)
    params = F.parameters(cartpole, ("mass", "damping"))
    shooting = F.Shooting(cartpole, noisy, ROWS, 0, F.channel_weights(noisy), 1)
    starts = FreeStarts(shooting, cartpole, params)
    x = np.linspace(-0.5, 0.5, len(params))
    r, jac = starts.data(x, 0)[:, 0], starts.jacobian(x, 0)
    # Rows: every window's start row, then its L predicted rows.
    assert jac.shape == (shooting.windows * (ROWS + 1) * 2 * cartpole.n_joints, len(params)) == (r.size, len(params))
    step = 1e-4
    numeric = [(starts.cost(x + step * e, 0) - starts.cost(x - step * e, 0)) / (2 * step) for e in np.eye(len(params))]
    np.testing.assert_allclose(2 * jac.T @ r, numeric, rtol=1e-3, atol=1e-4 * np.abs(numeric).max())
    shooting.close()


def test_the_jacobian_is_blind_to_every_windows_start(cartpole, exact_runs):
    """Projected: no column of it has a component a window's start could produce (J_s^T J = 0 per
    window), with friction fitted too."""
    noisy = _noisy(exact_runs, 2)
    params = F.parameters(cartpole, ("mass", "damping", "friction"))
    shooting = F.Shooting(cartpole, noisy, ROWS, 0, F.channel_weights(noisy), 1)
    starts = FreeStarts(shooting, cartpole, params)
    x = np.linspace(-0.5, 0.5, len(params))
    jac = starts.jacobian(x, 0)
    _, js = starts._linearised(x, 0, starts.solve(x, 0))
    blocks = jac.reshape(shooting.windows, -1, len(params))
    assert np.abs(np.einsum("wrc,wrn->wcn", js, blocks)).max() < 1e-9 * np.abs(jac).max() * np.abs(js).max()
    assert np.linalg.matrix_rank(jac) == len(params)  # the projection leaves every parameter a direction
    shooting.close()
