"""Camera helpers of the synthetic scenes: pinhole intrinsics, look-at and orbit poses, projection.

Poses are ``cam_from_object`` (pycolmap's ``cam_from_world``): ``X_cam = R @ X_object + t``, OpenCV camera
axes (x right, y down, z forward).  Pixels and ``K`` use the COLMAP convention (top-left pixel centre at
(0.5, 0.5)).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = ["intrinsics", "look_at", "orbit_camera", "project"]


def intrinsics(width: int, height: int, focal_factor: float = 1.1) -> np.ndarray:
    """Pinhole K (COLMAP pixel convention) with fx = fy = focal_factor * width, centred principal point."""
    f = focal_factor * width
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def look_at(
    center: Sequence[float] | np.ndarray, target: Sequence[float] | np.ndarray, roll_deg: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Pose of a camera at ``center`` looking at ``target`` with the object-frame +z up in the image.

    Returns ``(R, t)`` of ``cam_from_object`` (``X_cam = R @ X + t``, OpenCV axes); ``roll_deg`` rotates
    the camera about its optical axis.
    """
    c = np.asarray(center, dtype=np.float64)
    f = np.asarray(target, dtype=np.float64) - c
    f /= np.linalg.norm(f)
    x = np.cross(f, [0.0, 0.0, 1.0])
    nx = np.linalg.norm(x)
    if nx < 1e-9:
        raise ValueError("look_at: viewing direction is parallel to the up axis")
    x /= nx
    y = np.cross(f, x)
    R = np.stack([x, y, f])
    if roll_deg:
        a = math.radians(roll_deg)
        Rz = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0, 0, 1.0]])
        R = Rz @ R
    return R, -R @ c


def orbit_camera(
    azimuth_deg: float,
    elevation_deg: float,
    radius: float,
    lookat: Sequence[float] = (0.0, 0.0, 0.0),
    roll_deg: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """``cam_from_object`` (R, t) of a camera on a sphere around ``lookat``, looking at it.

    Azimuth is measured in the object's x-y plane from +x towards +y, elevation above that plane.
    """
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    L = np.asarray(lookat, dtype=np.float64)
    C = L + radius * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    return look_at(C, L, roll_deg)


def project(K: np.ndarray, R: np.ndarray, t: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Project object-frame points X (N, 3) with ``cam_from_object`` (R, t): (N, 2) COLMAP pixels."""
    Xc = np.asarray(X, dtype=np.float64) @ np.asarray(R).T + np.asarray(t).reshape(1, 3)
    p = Xc @ np.asarray(K).T
    return p[:, :2] / p[:, 2:3]
