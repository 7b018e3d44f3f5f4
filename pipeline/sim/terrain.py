"""Uneven ground, engine-neutral: the same terrain for every engine that models it.

``TileGround`` is a field of square tiles of side ``tile_m`` whose heights are uniform in
+-``amplitude_m``, a pure function of (seed, environment index, tile): an environment stands on the
same terrain in every run and in every engine (the proxy's rigid contacts read it per foot; MuJoCo
builds the tiles as boxes), and no draw of any other random stream is spent on it.
"""

from __future__ import annotations

import numpy as np


class TileGround:
    """Uneven ground: square tiles of side ``tile_m`` whose heights are uniform in +-``amplitude_m``,
    drawn per environment from ``seed`` and the environment's index (a fixed terrain per environment,
    the same in every run). Each tile is flat (normal +z); a foot stands on the tile under its centre."""

    def __init__(self, tile_m: float, amplitude_m: float, seed: int = 0):
        if tile_m <= 0 or amplitude_m < 0:
            raise ValueError(f"tile_m must be > 0 and amplitude_m >= 0, got {tile_m}, {amplitude_m}")
        self.tile_m, self.amplitude_m, self.seed = float(tile_m), float(amplitude_m), int(seed)

    def __call__(self, xy: np.ndarray, env: np.ndarray) -> np.ndarray:
        """(n, F) heights under (n, F, 2) points of environments ``env`` (n,)."""
        tiles = np.floor(xy / self.tile_m).astype(np.int64).view(np.uint64)
        key = np.asarray(env, dtype=np.uint64)[:, None] * np.uint64(0x9E3779B97F4A7C15)
        key = key ^ (tiles[..., 0] * np.uint64(0xBF58476D1CE4E5B9)) ^ (tiles[..., 1] * np.uint64(0x94D049BB133111EB))
        key = key + np.uint64(self.seed)
        # splitmix64's finaliser: a well-mixed 64-bit hash of (env, tile) (wrapping uint64 arithmetic).
        key = (key ^ (key >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        key = (key ^ (key >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        key = key ^ (key >> np.uint64(31))
        unit = (key >> np.uint64(11)).astype(np.float64) / float(1 << 53)
        return self.amplitude_m * (2.0 * unit - 1.0)
