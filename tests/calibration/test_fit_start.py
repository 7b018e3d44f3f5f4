"""Where a multiple-shooting window starts: a local cubic of the measured states, not the raw row
(``fit.smoothed_start``; why: its docstring and START_HALF_WIDTH_ROWS)."""

from __future__ import annotations

import numpy as np
import pytest

import robots
from pipeline.calibration import fit as F
from pipeline.calibration.logs import Run

DT_S = 0.02


def _run(q: np.ndarray, qd: np.ndarray, time_s: np.ndarray | None = None) -> Run:
    time_s = np.arange(len(q)) * DT_S if time_s is None else time_s
    return Run("synthetic", time_s, np.zeros((len(q), 1)), q, qd)


@pytest.mark.parametrize(("freq_hz", "error"), [(1.0, 1e-4), (2.0, 1e-3), (3.0, 3e-3)])
def test_a_smooth_signal_passes_nearly_unchanged(freq_hz, error):
    """Relative to the amplitude, at a 50 Hz log with +-4 ms of jitter, up to the excitation's 3 Hz."""
    rng = np.random.default_rng(0)
    # Irregular periods (a jittered control loop): the fit is in the logged times.
    time_s = np.cumsum(DT_S + rng.uniform(-0.004, 0.004, 400))
    w = 2 * np.pi * freq_hz
    run = _run(np.sin(w * time_s)[:, None], (w * np.cos(w * time_s))[:, None], time_s)
    for row in range(0, 400, 7):
        q, qd = F.smoothed_start(run, row)
        assert q[0] == pytest.approx(run.q[row, 0], abs=error)
        assert qd[0] == pytest.approx(run.qd[row, 0], abs=error * w)


def test_white_noise_at_the_start_is_cut():
    rng = np.random.default_rng(1)
    run = _run(rng.normal(size=(2000, 1)), rng.normal(size=(2000, 1)))
    starts = np.array([np.concatenate(F.smoothed_start(run, row)) for row in range(10, 1990)])
    assert np.all(starts.std(axis=0) < 0.75)
    # A raw row would keep the noise whole: the fit's windows start from the smoothed states.
    panda = robots.load("panda")
    t = np.arange(60) * DT_S
    noisy = Run(
        "noisy",
        t,
        np.zeros((60, len(panda.actuated))),
        np.tile(panda.default_pose, (60, 1)) + rng.normal(0, 0.003, (60, panda.n_joints)),
        rng.normal(0, 0.03, (60, panda.n_joints)),
    )
    shooting = F.Shooting(panda, [noisy], 10, 3, np.ones(2 * panda.n_joints), 1)
    for w, (_, row) in enumerate(shooting.starts):
        q, qd = F.smoothed_start(noisy, row)
        np.testing.assert_array_equal(shooting.start_q[w], q)
        np.testing.assert_array_equal(shooting.start_qd[w], qd)
        assert not np.allclose(shooting.start_qd[w], noisy.qd[row])
    shooting.close()
