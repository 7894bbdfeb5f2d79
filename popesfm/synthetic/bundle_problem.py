"""Bundle-adjustment problems with exact ground truth (for tests and ``pipelines/bench_bundle.py``).

Poses are pycolmap ``cam_from_world`` (``X_cam = R @ X_world + t``, OpenCV axes); pixels in the COLMAP
convention.  The world frame is image 1's camera frame (image 1 has the identity pose, like the prompt).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pycolmap

__all__ = ["SyntheticProblem", "make_synthetic_problem"]


@dataclass
class SyntheticProblem:
    """A bundle-adjustment problem with exact ground truth.

    ``rec`` is the noisy reconstruction to refine, ``gt`` the exact one (same ids); image 1 has the
    identity pose in both (world frame = image 1's camera frame, like the prompt).  ``outliers`` holds
    ``(image_id, point2D_idx)`` of the corrupted observations.
    """

    rec: pycolmap.Reconstruction
    gt: pycolmap.Reconstruction
    outliers: set[tuple[int, int]]
    noise_px: float


def _look_at(centre: np.ndarray, target: np.ndarray, up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    z = target - centre
    z /= np.linalg.norm(z)
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    r = np.stack([x, y, z])  # cam_from_world rotation (rows = camera axes in world)
    return r, -r @ centre


def make_synthetic_problem(
    num_images: int = 10,
    num_points: int = 400,
    noise_px: float = 0.5,
    outlier_fraction: float = 0.02,
    rot_noise_deg: float = 1.0,
    trans_noise: float = 0.05,
    point_noise: float = 0.02,
    focal_error: float = 0.0,
    camera_model: str = "SIMPLE_RADIAL",
    width: int = 640,
    height: int = 480,
    focal: float = 600.0,
    distortion: float = -0.03,
    radius: float = 4.0,
    seed: int = 0,
) -> SyntheticProblem:
    """Cameras on a band around a unit sphere of points, looking at its centre (object-centric).

    A point is observed by a camera when its outward normal faces the camera and it projects inside the
    image.  Observations get Gaussian noise ``noise_px``; ``outlier_fraction`` of them are moved 15-40 px.
    The noisy start perturbs every pose but image 1's by ``rot_noise_deg`` / ``trans_noise`` (relative to
    ``radius``), every point by ``point_noise`` and the focal length by ``focal_error`` (relative).
    All cameras share one pycolmap camera (id 1) of ``camera_model``.
    """
    rng = np.random.default_rng(seed)
    params = {
        "SIMPLE_PINHOLE": [focal, width / 2, height / 2],
        "PINHOLE": [focal, focal * 1.01, width / 2, height / 2],
        "SIMPLE_RADIAL": [focal, width / 2, height / 2, distortion],
        "RADIAL": [focal, width / 2, height / 2, distortion, distortion * 0.1],
        "OPENCV": [focal, focal * 1.01, width / 2, height / 2, distortion, distortion * 0.1, 1e-4, -1e-4],
    }[camera_model]
    cam = pycolmap.Camera(model=camera_model, width=width, height=height, params=params, camera_id=1)

    # world: unit sphere of points; cameras on a band of elevations
    normals = rng.normal(size=(num_points, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    pts = normals * (1.0 + 0.05 * rng.uniform(-1, 1, (num_points, 1)))
    poses = []
    for i in range(num_images):
        az = 2 * np.pi * i / num_images + rng.uniform(-0.1, 0.1)
        el = np.radians(rng.uniform(-25, 35))
        c = radius * np.array([np.cos(el) * np.sin(az), -np.sin(el), -np.cos(el) * np.cos(az)])
        poses.append(
            _look_at(c, rng.normal(scale=0.05, size=3), np.array([0.0, -1.0, 0.0]) + rng.normal(scale=0.05, size=3))
        )
    # re-express the world in camera 1's frame (image 1 = identity, like the prompt)
    r1, t1 = poses[0]
    pts = pts @ r1.T + t1
    normals = normals @ r1.T
    poses = [(r @ r1.T, t - r @ r1.T @ t1) for r, t in poses]

    gt, rec = pycolmap.Reconstruction(), pycolmap.Reconstruction()
    gt.add_camera_with_trivial_rig(cam)
    noisy_cam = pycolmap.Camera(model=camera_model, width=width, height=height, params=params, camera_id=1)
    if focal_error:
        p = np.asarray(noisy_cam.params, dtype=np.float64)
        p[list(noisy_cam.focal_length_idxs())] *= 1.0 + focal_error
        noisy_cam.params = p.tolist()
    rec.add_camera_with_trivial_rig(noisy_cam)

    tracks: list[list[tuple[int, int]]] = [[] for _ in range(num_points)]
    outliers: set[tuple[int, int]] = set()
    for i, (r, t) in enumerate(poses):
        iid = i + 1
        xc = pts @ r.T + t
        centre = -r.T @ t
        facing = np.einsum("ij,ij->i", normals, centre - pts) > 0
        uv = np.full((num_points, 2), -1.0)
        front = xc[:, 2] > 0
        uv[front] = np.asarray(cam.img_from_cam(xc[front]), dtype=np.float64)
        inside = front & facing & (uv[:, 0] > 1) & (uv[:, 0] < width - 1) & (uv[:, 1] > 1) & (uv[:, 1] < height - 1)
        vis = np.flatnonzero(inside)
        meas = uv[vis] + rng.normal(scale=noise_px, size=(len(vis), 2))
        n_out = int(round(outlier_fraction * len(vis)))
        out_idx = rng.choice(len(vis), size=n_out, replace=False) if n_out else np.zeros(0, int)
        ang = rng.uniform(0, 2 * np.pi, n_out)
        meas[out_idx] += rng.uniform(15, 40, n_out)[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1)
        for k, j in enumerate(vis.tolist()):
            tracks[j].append((iid, k))
        outliers.update((iid, int(k)) for k in out_idx.tolist())
        gt.add_image_with_trivial_frame(
            pycolmap.Image(name=f"{iid:04d}.png", keypoints=meas, camera_id=1, image_id=iid),
            pycolmap.Rigid3d(pycolmap.Rotation3d(r), t),
        )
        if i == 0:
            rn, tn = r, t
        else:
            dr = pycolmap.Rotation3d(np.radians(rot_noise_deg) * rng.normal(size=3) / np.sqrt(3)).matrix()
            rn, tn = dr @ r, t + trans_noise * radius * rng.normal(size=3) / np.sqrt(3)
        rec.add_image_with_trivial_frame(
            pycolmap.Image(name=f"{iid:04d}.png", keypoints=meas, camera_id=1, image_id=iid),
            pycolmap.Rigid3d(pycolmap.Rotation3d(rn), tn),
        )
    for j, tr in enumerate(tracks):
        if len(tr) < 2:
            continue
        a, b = pycolmap.Track(), pycolmap.Track()
        for iid, k in tr:
            a.add_element(iid, k)
            b.add_element(iid, k)
        pid = gt.add_point3D(pts[j], a)
        pid2 = rec.add_point3D(pts[j] + point_noise * rng.normal(size=3) / np.sqrt(3), b)
        assert pid == pid2
    return SyntheticProblem(rec=rec, gt=gt, outliers=outliers, noise_px=noise_px)
