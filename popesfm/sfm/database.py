"""A COLMAP database built from popesfm's semi-dense matches, for pycolmap's incremental mapper.

Semi-dense matchers give keypoints that differ per pair; each image's matched keypoints are quantised to
a grid (``cell_size`` px, :class:`popesfm.sfm.tracks.KeypointStore`) so the same surface point gets the
same keypoint id in every pair, and tracks can span many views.  Every pair is then verified by COLMAP's
calibrated two-view geometry (essential / fundamental / homography with RANSAC) before it enters the
correspondence graph.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..types import Matches
from .views import View


@dataclass
class PairStats:
    num_matches: int
    num_inliers: int
    config: int


CAMERA_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV")  # those make_camera builds


def make_camera(model: str, width: int, height: int, K: np.ndarray, camera_id: int):
    """A pycolmap camera of ``model`` from a pinhole K (COLMAP pixel convention), distortion zero."""
    import pycolmap

    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    f = (fx + fy) / 2
    params = {
        "SIMPLE_PINHOLE": [f, cx, cy],
        "PINHOLE": [fx, fy, cx, cy],
        "SIMPLE_RADIAL": [f, cx, cy, 0.0],
        "RADIAL": [f, cx, cy, 0.0, 0.0],
        "OPENCV": [fx, fy, cx, cy, 0.0, 0.0, 0.0, 0.0],
    }
    if model not in params:
        raise ValueError(f"unsupported camera model {model!r}; use one of {', '.join(params)}")
    cam = pycolmap.Camera(model=model, width=int(width), height=int(height), params=params[model])
    cam.camera_id = camera_id
    return cam


def build_database(
    db_path: Path,
    views: list[View],
    cameras: dict,
    pair_matches: Mapping[tuple[int, int], Matches],
    cell_size: float,
    min_inliers: int,
    max_error: float = 4.0,
) -> dict[tuple[int, int], PairStats]:
    """Write cameras, rigs, images, frames, quantised keypoints, matches and verified geometries.

    ``cameras`` maps ``view.camera_key`` -> pycolmap.Camera (camera_id set); view ``image_id`` s are
    assigned here (1-based, in list order, deterministic so a resumed run gets the same ids).
    Returns per-pair statistics keyed by view-index pairs.

    Pairs are read in the dict's order: keypoint ids depend on it (ids are only appended), so a database
    rebuilt with extra pairs *appended* (the mapper's retry pass) keeps every earlier keypoint's id.
    """
    import pycolmap

    from .tracks import KeypointStore

    db_path = Path(db_path)
    if db_path.exists():
        db_path.unlink()
    db_path.parent.mkdir(parents=True, exist_ok=True)
    stores = [KeypointStore(cell_size=cell_size) for _ in views]
    pair_ids: dict[tuple[int, int], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    for (i, j), m in pair_matches.items():
        if len(m) == 0:
            continue
        ia = stores[i].add(m.kpts0)
        ib = stores[j].add(m.kpts1)
        pair_ids[(i, j)] = (ia, ib, m.confidence)

    db = pycolmap.Database.open(str(db_path))
    stats: dict[tuple[int, int], PairStats] = {}
    try:
        rig_of_camera: dict[int, int] = {}
        for cam in cameras.values():
            cid = db.write_camera(cam, use_camera_id=True)
            assert cid == cam.camera_id
            rig = pycolmap.Rig(rig_id=cid)
            rig.add_ref_sensor(cam.sensor_id)
            rig_of_camera[cid] = db.write_rig(rig, use_rig_id=True)
        for idx, v in enumerate(views):
            cam = cameras[v.camera_key]
            img = pycolmap.Image(name=v.name, camera_id=cam.camera_id, image_id=idx + 1)
            iid = db.write_image(img, use_image_id=True)
            v.image_id = iid
            frame = pycolmap.Frame(rig_id=rig_of_camera[cam.camera_id], frame_id=iid)
            frame.add_data_id(pycolmap.data_t(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, cam.camera_id), iid))
            db.write_frame(frame, use_frame_id=True)
            kp = stores[idx].keypoints()
            db.write_keypoints(iid, kp.astype(np.float32).reshape(-1, 2))
        opts = pycolmap.TwoViewGeometryOptions()
        opts.min_num_inliers = int(min_inliers)
        opts.ransac.max_error = float(max_error)
        opts.ransac.random_seed = 0
        opts.detect_watermark = False
        for (i, j), (ia, ib, _conf) in pair_ids.items():
            pairs = np.unique(np.stack([ia, ib], axis=1), axis=0).astype(np.uint32)
            # one keypoint may not match two keypoints of the other image: keep the first of each
            _, first_a = np.unique(pairs[:, 0], return_index=True)
            pairs = pairs[np.sort(first_a)]
            _, first_b = np.unique(pairs[:, 1], return_index=True)
            pairs = pairs[np.sort(first_b)]
            va, vb = views[i], views[j]
            db.write_matches(va.image_id, vb.image_id, pairs)
            ka, kb = stores[i].keypoints(), stores[j].keypoints()
            tvg = pycolmap.estimate_calibrated_two_view_geometry(
                cameras[va.camera_key],
                ka.astype(np.float64),
                cameras[vb.camera_key],
                kb.astype(np.float64),
                pairs,
                opts,
            )
            n_in = len(tvg.inlier_matches)
            stats[(i, j)] = PairStats(len(pairs), n_in, int(tvg.config))
            if n_in >= min_inliers:
                db.write_two_view_geometry(va.image_id, vb.image_id, tvg)
    finally:
        db.close()
    return stats
