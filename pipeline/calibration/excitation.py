"""Excitation signals for identification runs: chirps and multisines, one column per actuated joint.

Signals are built at the control rate and scaled per joint so that their peak stays within an
amplitude and their peak rate within a speed (``scale_to``): a PD target moves at most that fast,
so a run stays inside joint and velocity limits. Columns differ between joints (random phases, a
chirp's start shifted per joint) so that the joints' parameters are not excited in lockstep, which
would make them collinear in the fit.
"""

from __future__ import annotations

import numpy as np

KINDS = ("chirp", "multisine")
LOW_HZ = 0.1
"""Lowest excitation frequency (Hz)."""
HIGH_HZ = 3.0
"""Highest excitation frequency (Hz): below the 50 Hz control rate's Nyquist by far, so a held command
follows the signal, and above the shipped robots' pole and PD bandwidths, so inertia shows."""
KNEE_HZ = 0.5
MULTISINE_COMPONENTS = 12


def chirp(time_s: np.ndarray, columns: int, rng: np.random.Generator) -> np.ndarray:
    """(T, columns) linear chirps LOW_HZ -> HIGH_HZ -> LOW_HZ over the run (up then down, so every
    frequency is seen in both halves), each column phase-shifted at random."""
    duration = time_s[-1] - time_s[0] + 1e-12
    half = duration / 2
    tau = np.where(time_s <= half, time_s, duration - time_s)[:, None]
    rate = (HIGH_HZ - LOW_HZ) / half
    phase_shift = rng.uniform(0, 2 * np.pi, columns)
    phase = 2 * np.pi * (LOW_HZ * tau + 0.5 * rate * tau**2)
    # Mirror the phase of the second half so the signal is continuous at the turn.
    turn = 2 * np.pi * (LOW_HZ * half + 0.5 * rate * half**2)
    phase = np.where(time_s[:, None] <= half, phase, 2 * turn - phase)
    freq = LOW_HZ + rate * tau
    return np.sin(phase + phase_shift) * _envelope(freq)


def _envelope(freq_hz: np.ndarray) -> np.ndarray:
    """Amplitude per frequency: 1 up to KNEE_HZ, then KNEE_HZ / f (a constant velocity amplitude),
    so that a rate limit caps the high frequencies without shrinking the low ones."""
    return KNEE_HZ / np.maximum(freq_hz, KNEE_HZ)


def multisine(time_s: np.ndarray, columns: int, rng: np.random.Generator) -> np.ndarray:
    """(T, columns) sums of MULTISINE_COMPONENTS sines log-spaced over [2 LOW_HZ, HIGH_HZ], amplitudes
    by ``_envelope``, random phases."""
    freqs = np.geomspace(LOW_HZ * 2, HIGH_HZ, MULTISINE_COMPONENTS)
    amps = _envelope(freqs)
    phases = rng.uniform(0, 2 * np.pi, (columns, MULTISINE_COMPONENTS))
    arg = 2 * np.pi * time_s[:, None, None] * freqs[None, None, :] + phases[None]
    return (amps * np.sin(arg)).sum(axis=-1)


def signal(kind: str, time_s: np.ndarray, columns: int, rng: np.random.Generator) -> np.ndarray:
    if kind == "chirp":
        return chirp(time_s, columns, rng)
    if kind == "multisine":
        return multisine(time_s, columns, rng)
    raise ValueError(f"unknown excitation {kind!r} (known: {', '.join(KINDS)})")


def scale_to(raw: np.ndarray, dt_s: float, amplitude: np.ndarray, rate: np.ndarray) -> np.ndarray:
    """``raw`` (T, A) scaled per column so that max |x| <= amplitude and max |dx/dt| <= rate."""
    peak = np.abs(raw).max(axis=0) + 1e-12
    peak_rate = np.abs(np.diff(raw, axis=0)).max(axis=0) / dt_s + 1e-12
    return raw * np.minimum(amplitude / peak, rate / peak_rate)
