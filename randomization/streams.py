"""Random draws keyed by (stream, environment, episode): pairing that survives terminations.

Episodes pair across domains only if environment i's k-th episode sees the same draws in every
domain, whatever the other environments did. A stream shared by the batch breaks that at the first
termination: the reset draws for one environment shift every later draw of all the others. So
every random quantity here is a function of its key alone:

- at a reset, :func:`episode_rng` gives environment i's episode k its own ``np.random.Generator``
  per stream (``world``: physical parameters, latency, noise and bias scales, bias signs;
  ``start``: initial state and goal), seeded by ``SeedSequence([seed, stream, i, k])``;
- at a step, :func:`keyed_uniform` and :func:`keyed_normal` give per-step draws (observation
  noise, pushes, control-period jitter) as a counter-based hash of ``(seed, stream, i, k, step,
  element)``: vectorised over the batch, and independent of which environments are still running.

The hash is SplitMix64's finaliser (Steele, Lea and Flood, "Fast splittable pseudorandom number
generators", OOPSLA 2014) applied to the key words in turn; its 53 high bits give a uniform double.
numpy's own bit generators cannot be keyed per element without one generator object per element,
which costs ~100x more per step for 1024 environments.
"""

from __future__ import annotations

import numpy as np

STREAMS = {"world": 1, "start": 2, "noise": 3, "push": 4, "push_direction": 5, "jitter": 6}
"""Stream ids: each kind of draw has its own, so adding draws to one never shifts another."""

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_TWO_TO_MINUS_53 = 2.0**-53


def episode_rng(seed: int, stream: str, env: int, episode: int) -> np.random.Generator:
    """The generator of one (stream, environment, episode)."""
    return np.random.default_rng([int(seed), STREAMS[stream], int(env), int(episode)])


def _mix(z: np.ndarray) -> np.ndarray:
    z = (z ^ (z >> np.uint64(30))) * _M1
    z = (z ^ (z >> np.uint64(27))) * _M2
    return z ^ (z >> np.uint64(31))


def _hash(seed: int, stream: str, env: np.ndarray, episode: np.ndarray, step: np.ndarray, size: int) -> np.ndarray:
    """(N, size) uint64: one hash per environment and element (uint64 arithmetic wraps, as intended)."""
    with np.errstate(over="ignore"):
        h = np.full(len(env), np.uint64(int(seed) & 0xFFFFFFFFFFFFFFFF)) * _GOLDEN + np.uint64(STREAMS[stream])
        for word in (env, episode, step):
            h = _mix(h ^ (np.asarray(word).astype(np.uint64) + _GOLDEN))
        element = np.arange(size, dtype=np.uint64)
        return _mix(h[:, None] ^ (element[None, :] * _GOLDEN + _GOLDEN))


def keyed_uniform(
    seed: int, stream: str, env: np.ndarray, episode: np.ndarray, step: np.ndarray, size: int
) -> np.ndarray:
    """(N, size) uniform draws in [0, 1), row i a function of (seed, stream, env[i], episode[i], step[i]) only."""
    return (_hash(seed, stream, env, episode, step, size) >> np.uint64(11)).astype(np.float64) * _TWO_TO_MINUS_53


def keyed_normal(
    seed: int, stream: str, env: np.ndarray, episode: np.ndarray, step: np.ndarray, size: int
) -> np.ndarray:
    """(N, size) standard normal draws (Box-Muller on two keyed uniforms per element)."""
    u = keyed_uniform(seed, stream, env, episode, step, 2 * size)
    radius = np.sqrt(-2.0 * np.log1p(-u[:, :size]))  # 1 - u is in (0, 1]: log is finite
    return radius * np.cos(2.0 * np.pi * u[:, size:])
