"""URDF geometry shared by the physics description (robots.urdf) and the recording (reports.recording):
joint kinds, number lists, and rotation matrices in the URDF's conventions. Numpy only, no engine."""

from __future__ import annotations

import math

import numpy as np

MOVABLE_JOINT_TYPES = ("revolute", "continuous", "prismatic")
"""URDF joint types with one degree of freedom that we simulate (floating and planar are rejected)."""


def parse_numbers(text: str) -> tuple[float, ...]:
    """A URDF number list such as ``xyz="0 0 0.1"`` as floats, in order (none for blank text).

    Raises the ``ValueError`` of ``float`` on a token that is not a number; counting and finiteness
    are the caller's to check (the URDF parser rejects them, the recording tolerates them).
    """
    return tuple(float(p) for p in text.split())


def rpy_to_matrix(rpy: tuple[float, float, float]) -> np.ndarray:
    """URDF fixed-axis roll-pitch-yaw: R = Rz(yaw) @ Ry(pitch) @ Rx(roll)."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = (
        math.cos(r),
        math.sin(r),
        math.cos(p),
        math.sin(p),
        math.cos(y),
        math.sin(y),
    )
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def rpy_to_matrix_expanded(rpy: np.ndarray) -> np.ndarray:
    """The rotation of :func:`rpy_to_matrix`, with the product Rz Ry Rx written out entry by entry.

    The two agree to about 1e-16 but not bit for bit (the matrix products round differently), so
    each caller keeps the one its published numbers were made with: inertias (robots.urdf) use
    :func:`rpy_to_matrix`, the recording's visual bounds this one. Merge them only together with a
    change that may move those numbers in their last bit.
    """
    (cr, cp, cy), (sr, sp, sy) = np.cos(rpy), np.sin(rpy)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def axis_angle_matrices(axis: np.ndarray, angle_rad: np.ndarray) -> np.ndarray:
    """Rotations about a unit axis, one per angle (Rodrigues): shape (len(angle_rad), 3, 3)."""
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    s, c = np.sin(angle_rad)[:, None, None], np.cos(angle_rad)[:, None, None]
    return np.eye(3) + s * k + (1 - c) * (k @ k)
