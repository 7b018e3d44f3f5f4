"""URDF geometry shared by the physics description and the recording: conventions and agreement."""

from __future__ import annotations

import math

import numpy as np
import pytest

import reports.recording as recording
import robots.urdf
from robots.geometry import (
    MOVABLE_JOINT_TYPES,
    axis_angle_matrices,
    parse_numbers,
    rpy_to_matrix,
    rpy_to_matrix_expanded,
)


def elementary(axis: int, angle: float) -> np.ndarray:
    """Rotation about the x (0), y (1) or z (2) axis, written out by hand."""
    c, s = math.cos(angle), math.sin(angle)
    i, j = [k for k in range(3) if k != axis]
    m = np.eye(3)
    m[i, i], m[i, j], m[j, i], m[j, j] = c, -s, s, c
    if axis == 1:  # about y the sine terms sit the other way round (z x x = y)
        m = m.T
    return m


ANGLES = np.random.default_rng(0).uniform(-math.pi, math.pi, size=(200, 3))


@pytest.mark.parametrize("rpy", ANGLES[:20])
def test_rpy_is_fixed_axis_roll_then_pitch_then_yaw(rpy):
    r, p, y = (float(v) for v in rpy)
    reference = elementary(2, y) @ elementary(1, p) @ elementary(0, r)
    np.testing.assert_allclose(rpy_to_matrix((r, p, y)), reference, atol=1e-15)


def test_elementary_rotations_turn_the_axes_the_urdf_way():
    x, y, z = np.eye(3)
    np.testing.assert_allclose(rpy_to_matrix((0.0, 0.0, math.pi / 2)) @ x, y, atol=1e-15)  # yaw: x -> y
    np.testing.assert_allclose(rpy_to_matrix((0.0, math.pi / 2, 0.0)) @ z, x, atol=1e-15)  # pitch: z -> x
    np.testing.assert_allclose(rpy_to_matrix((math.pi / 2, 0.0, 0.0)) @ y, z, atol=1e-15)  # roll: y -> z


def test_rpy_matrices_are_rotations():
    for rpy in ANGLES:
        m = rpy_to_matrix(tuple(float(v) for v in rpy))
        np.testing.assert_allclose(m @ m.T, np.eye(3), atol=1e-14)
        assert np.linalg.det(m) == pytest.approx(1.0, abs=1e-14)


def test_the_expanded_rpy_matrix_is_the_same_rotation():
    # Equal to rounding, not bit for bit: which is why each caller keeps its own (see robots.geometry).
    for rpy in ANGLES:
        np.testing.assert_allclose(rpy_to_matrix_expanded(rpy), rpy_to_matrix(tuple(float(v) for v in rpy)), atol=1e-15)


def test_axis_angle_matches_the_elementary_rotations_and_fixes_its_axis():
    angles = ANGLES[:, 0]
    for axis in range(3):
        unit = np.eye(3)[axis]
        matrices = axis_angle_matrices(unit, angles)
        assert matrices.shape == (len(angles), 3, 3)
        for m, angle in zip(matrices, angles, strict=True):
            np.testing.assert_allclose(m, elementary(axis, angle), atol=1e-15)
            np.testing.assert_allclose(m @ unit, unit, atol=1e-15)
    tilted = np.array([1.0, 2.0, 2.0]) / 3.0
    np.testing.assert_allclose(axis_angle_matrices(tilted, np.array([2 * math.pi]))[0], np.eye(3), atol=1e-14)


def test_parse_numbers_reads_urdf_number_lists():
    assert parse_numbers("0 -1.5  2e-3\t4") == (0.0, -1.5, 0.002, 4.0)
    assert parse_numbers("  ") == ()
    assert math.isnan(parse_numbers("nan")[0])  # finiteness is the caller's check
    with pytest.raises(ValueError, match="could not convert"):
        parse_numbers("0 x 1")


def test_physics_and_recording_share_one_definition():
    assert MOVABLE_JOINT_TYPES == ("revolute", "continuous", "prismatic")
    assert robots.urdf.MOVABLE_JOINT_TYPES is MOVABLE_JOINT_TYPES
    assert recording.MOVABLE_JOINT_TYPES is MOVABLE_JOINT_TYPES
    assert robots.urdf.rpy_to_matrix is rpy_to_matrix
