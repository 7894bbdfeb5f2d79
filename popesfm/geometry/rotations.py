"""Rotation helpers: the one home of rotation angles (through scipy, whose conversion is numerically stable
near 0 and 180 degrees, unlike ``arccos((trace - 1) / 2)``)."""

from __future__ import annotations

import numpy as np


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle in degrees (0 to 180) of the rotation ``R`` (3x3; need not be exactly orthonormal)."""
    from scipy.spatial.transform import Rotation

    return float(np.degrees(Rotation.from_matrix(np.asarray(R, np.float64)).magnitude()))


def rotation_difference_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Geodesic angle in degrees between two rotations: the angle of ``R_a^T R_b``."""
    return rotation_angle_deg(np.asarray(R_a, np.float64).T @ np.asarray(R_b, np.float64))
