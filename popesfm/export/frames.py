"""The frame an export is written in: the prompt camera's frame (default) or a canonical object frame.

An :class:`ExportFrame` is the similarity ``X_frame = scale * R @ (X_world - centre)`` from the
reconstruction's world (the prompt camera's frame, model units) to the exported frame.

``frame="prompt"``
    ``R = I``, ``centre = 0``: the prompt camera's frame (OpenCV axes: x right, y down, z forward of the
    prompt view).  ``scale = 1`` (model units, the reconstruction's arbitrary scale) unless an object
    size is given.
``frame="canonical"``
    * the object points are first cleaned by statistical outlier removal (:func:`inlier_mask`: a point
      is an outlier when its mean distance to its ``nb_neighbors`` nearest neighbours exceeds the mean of
      that quantity plus ``std_ratio`` standard deviations -- the rule of open3d's
      ``remove_statistical_outlier``);
    * axes: principal axes of the cleaned points (eigenvectors of their covariance about their mean),
      x the largest-variance axis, then y, z;
    * origin: the robust centre -- the **median** of the cleaned points' coordinates along each of those
      axes (a per-axis median taken in the object's own axes, so the frame does not depend on how the
      reconstruction's world happens to be oriented);
    * signs: the third moment ``mean(((p - origin) . e)^3)`` along x and along y is positive (the longer
      tail of the points points to +x, +y); when it is (numerically) zero the axis is oriented so that
      its largest-magnitude component is positive; z = x cross y (right-handed);
    * unit: the object's diameter (largest distance between two cleaned points) is 1.
``object_size`` (metres)
    With either frame, the object's diameter is taken to be ``object_size`` metres and the frame is
    scaled so that one unit is one metre (BOP files then get millimetres).

Poses: :meth:`ExportFrame.pose` maps a model ``cam_from_world`` ``(R, t)`` to ``cam_from_frame``
``(R R_f^T, scale * (R centre + t))`` -- camera axes unchanged (OpenCV), translation in frame units.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

FRAMES = ("prompt", "canonical")


@dataclass(frozen=True)
class ExportFrame:
    """``X_frame = scale * R @ (X_world - centre)``; ``units`` names the unit of ``X_frame``.

    ``units`` is ``"model"`` (the reconstruction's own, arbitrary scale), ``"diameter"`` (object
    diameter = 1) or ``"m"`` (metres, from ``object_size``).  ``diameter`` is the object's diameter in
    model units (NaN when it was not needed and there are no points).
    """

    name: str
    R: np.ndarray
    centre: np.ndarray
    scale: float
    units: str
    diameter: float
    num_points: int = 0

    def points(self, X: np.ndarray) -> np.ndarray:
        """(N, 3) world points -> frame points."""
        X = np.asarray(X, dtype=np.float64).reshape(-1, 3)
        return self.scale * (X - self.centre) @ self.R.T

    def points_to_world(self, Y: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`points`."""
        Y = np.asarray(Y, dtype=np.float64).reshape(-1, 3)
        return Y @ self.R / self.scale + self.centre

    def pose(self, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Model ``cam_from_world`` ``(R, t)`` -> ``cam_from_frame`` (OpenCV axes, frame units)."""
        R = np.asarray(R, dtype=np.float64).reshape(3, 3)
        t = np.asarray(t, dtype=np.float64).reshape(3)
        return R @ self.R.T, self.scale * (R @ self.centre + t)

    def matrix(self) -> np.ndarray:
        """4x4 ``frame_from_world`` similarity (upper-left block ``scale * R``)."""
        M = np.eye(4)
        M[:3, :3] = self.scale * self.R
        M[:3, 3] = -self.scale * self.R @ self.centre
        return M

    @property
    def diameter_in_frame(self) -> float:
        return float(self.diameter * self.scale)

    def to_json(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "units": self.units,
            "scale": float(self.scale),
            "R": self.R.tolist(),
            "centre": self.centre.tolist(),
            "diameter_model_units": float(self.diameter),
            "diameter": self.diameter_in_frame,
            "num_points": int(self.num_points),
            "definition": "X_frame = scale * R @ (X_world - centre); world = the reconstruction's "
            "(prompt camera) frame in model units",
        }


def inlier_mask(points: np.ndarray, nb_neighbors: int = 20, std_ratio: float = 2.0) -> np.ndarray:
    """Statistical outlier removal with open3d's rule, in scipy: (N,) bool, True = kept.

    As open3d's ``remove_statistical_outlier``: for each point the mean distance to its ``nb_neighbors``
    nearest points (the point itself included, at distance 0) is computed; a point is kept when that mean
    is below ``mean + std_ratio * std`` of all the means (sample standard deviation).  With at most
    ``nb_neighbors`` points every point is kept.
    """
    from scipy.spatial import cKDTree

    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n = len(P)
    if n <= nb_neighbors:
        return np.ones(n, dtype=bool)
    d, _ = cKDTree(P).query(P, k=nb_neighbors)
    md = d.mean(axis=1)
    return md < md.mean() + std_ratio * md.std(ddof=1)


def diameter(points: np.ndarray) -> float:
    """Largest distance between two of the points (exact: over the convex hull's vertices)."""
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(P) < 2:
        return 0.0
    cand = P
    if len(P) > 50:
        try:
            from scipy.spatial import ConvexHull

            cand = P[ConvexHull(P).vertices]
        except Exception:  # degenerate (planar / collinear) clouds: fall back to all points
            cand = P
    if len(cand) > 4000:  # still large (e.g. a sphere-like hull): bound the work, exact up to sampling
        cand = cand[np.linspace(0, len(cand) - 1, 4000).astype(int)]
    best = 0.0
    for i in range(0, len(cand), 512):
        d = np.linalg.norm(cand[i : i + 512, None, :] - cand[None, :, :], axis=-1)
        best = max(best, float(d.max()))
    return best


def canonical_axes(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Canonical axes and origin of (already cleaned) object points (see the module docstring).

    Returns ``(R, origin)``: ``R`` is a 3x3 rotation whose rows are the canonical x, y, z axes, ``origin``
    the robust centre in the input coordinates.  Equivariant: rotating / translating / scaling the input
    moves the frame with it.
    """
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    mean = P.mean(axis=0)
    C = (P - mean).T @ (P - mean) / max(len(P), 1)
    w, V = np.linalg.eigh(C)  # ascending
    axes = V[:, ::-1].T.copy()  # rows: largest variance first
    Y = (P - mean) @ axes.T
    med = np.median(Y, axis=0)
    origin = mean + axes.T @ med
    Y = Y - med
    scale = float(np.sqrt(max(w.max(), 1e-300)))
    for k in range(2):
        m3 = float(np.mean(Y[:, k] ** 3)) / scale**3
        e = axes[k]
        s = np.sign(m3) if abs(m3) > 1e-9 else np.sign(e[np.argmax(np.abs(e))])
        axes[k] = s * e
    axes[2] = np.cross(axes[0], axes[1])
    return axes, origin


def make_frame(
    points: np.ndarray,
    frame: str = "prompt",
    object_size: float | None = None,
    nb_neighbors: int = 20,
    std_ratio: float = 2.0,
) -> ExportFrame:
    """Build the :class:`ExportFrame` for ``frame`` ("prompt" | "canonical") from the model's points.

    ``points``: (N, 3) object points in the model world.  ``object_size``: the object's diameter in
    metres, or ``None``.  Raises ``ValueError`` when the frame needs points and there are too few.
    """
    if frame not in FRAMES:
        raise ValueError(f"unknown frame {frame!r} (choose from {', '.join(FRAMES)})")
    if object_size is not None and not (np.isfinite(object_size) and object_size > 0):
        raise ValueError(f"--object-size must be a positive length in metres (got {object_size})")
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    P = P[np.all(np.isfinite(P), axis=1)]
    needs_points = frame == "canonical" or object_size is not None
    if not needs_points:
        d = diameter(P[inlier_mask(P, nb_neighbors, std_ratio)]) if len(P) >= 2 else float("nan")
        return ExportFrame("prompt", np.eye(3), np.zeros(3), 1.0, "model", d, len(P))
    if len(P) < 4:
        why = "a canonical frame" if frame == "canonical" else "--object-size"
        raise ValueError(f"{why} needs the object's 3D points, but the model has only {len(P)}")
    clean = P[inlier_mask(P, nb_neighbors, std_ratio)]
    d = diameter(clean)
    if not d > 0:
        raise ValueError("the object's points all coincide: cannot measure its size")
    if frame == "canonical":
        R, c = canonical_axes(clean)
    else:
        c, R = np.zeros(3), np.eye(3)
    if object_size is not None:
        scale, units = float(object_size) / d, "m"
    elif frame == "canonical":
        scale, units = 1.0 / d, "diameter"
    else:
        scale, units = 1.0, "model"
    return ExportFrame(frame, R, c, scale, units, d, len(P))
