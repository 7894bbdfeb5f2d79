"""Bootstrap: the model's first two views.  The prompt gets a camera COLMAP accepts
(:func:`centre_prompt_camera`); POPE's two-view pose between the prompt and each of the
``mapper.init_candidates`` views sharing the most verified matches with it is triangulated, and the pair
with the most points seen under a useful angle starts the model (:func:`register_initial`).

The world frame is the prompt camera's (its ``cam_from_world`` is the identity); the two-view pose is
``X_view = R X_prompt + t`` with ``|t| = 1``, so the unit of length is the distance between the prompt camera
and the bootstrap view.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from ..geometry.rotations import rotation_angle_deg
from ..geometry.twoview import relative_pose
from ..types import Matches
from .pairs import PairMatches
from .register import finalise_failures
from .run import ReconstructError, RunState, bundle, mapper_options, tri_options

log = logging.getLogger(__name__)


def centre_prompt_camera(run: RunState, pair_matches: PairMatches) -> None:
    """Give the prompt a camera COLMAP accepts.  A crop's principal point lies outside the crop when the
    object is off the photo's centre (``cx_crop = (cx - x0) * scale < 0``), and an upscaled crop of a small
    object has a focal length of many crop widths; pycolmap calls such a camera bogus and its triangulator
    skips the image (measured on LM-O: every bootstrap with the prompt ended with 0 points).  Same rays,
    valid camera: the prompt's keypoints are placed on a larger virtual canvas whose centre is the principal
    point (keypoints shifted by the canvas offset, K and size changed to match).  The prompt keeps the
    identity pose; only its camera in the model describes the canvas (``report.json`` -> ``prompt``)."""
    import pycolmap

    p = run.prompt
    K = np.asarray(p.K, float)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    cam = pycolmap.Camera(model="PINHOLE", width=int(p.width), height=int(p.height), params=[fx, fy, cx, cy])
    if not cam.has_bogus_params(0.1, 10.0, 1.0):
        return
    w2 = int(np.ceil(max(2 * max(cx, p.width - cx), fx / 8.0, p.width)))
    h2 = int(np.ceil(max(2 * max(cy, p.height - cy), fy / 8.0, p.height)))
    off = np.array([w2 / 2.0 - cx, h2 / 2.0 - cy])
    for key, m in list(pair_matches.items()):
        if key[0] == 0:  # the prompt is run.all[0]: pairs (0, j) carry its keypoints as kpts0
            pair_matches[key] = Matches(np.asarray(m.kpts0, float) + off, m.kpts1, m.confidence, m.rotation)
    Kc = K.copy()
    Kc[0, 2], Kc[1, 2] = w2 / 2.0, h2 / 2.0
    run.report["prompt_canvas"] = {
        "size": [w2, h2],
        "offset": [round(float(off[0]), 3), round(float(off[1]), 3)],
        "reason": "the crop's principal point / focal length make a camera COLMAP "
        "rejects; keypoints moved onto a centred canvas (same rays)",
    }
    p.K, p.width, p.height = Kc, w2, h2


def register_initial(run: RunState, pair_stats) -> bool:
    """Bootstrap: POPE two-view pose between the prompt and the best few views; keep the best."""
    import pycolmap
    from scipy.spatial.transform import Rotation

    mc = run.cfg.mapper
    opts = mapper_options(run)
    tri = tri_options()
    cands = sorted(
        ((st.num_inliers, j) for (i, j), st in pair_stats.items() if i == 0 and st.num_inliers >= mc.min_pair_inliers),
        reverse=True,
    )[: mc.init_candidates]
    if not cands:
        run.report["bootstrap"] = {
            "status": "failed",
            "reason": f"no view shares enough verified matches with the prompt (need {mc.min_pair_inliers})",
        }
        return False
    tried = []
    best = None
    graph = run.cache.correspondence_graph
    prompt = run.prompt
    for n_in, j in cands:
        v = run.all[j]
        corr = graph.extract_matches_between_images(prompt.image_id, v.image_id)
        corr = np.asarray(corr, dtype=np.int64).reshape(-1, 2)
        kp0 = np.asarray(run.db.read_keypoints(prompt.image_id))[:, :2]
        kp1 = np.asarray(run.db.read_keypoints(v.image_id))[:, :2]
        x0, x1 = kp0[corr[:, 0]], kp1[corr[:, 1]]
        tv = relative_pose(x0, x1, prompt.K, v.K, run.cfg.twoview)
        entry = {
            "view": v.name,
            "verified_matches": int(n_in),
            "status": "ok" if tv.ok else "failed",
            "reason": tv.reason,
            "inliers": int(tv.num_inliers),
            "model": tv.model,
            "rot_sigma_deg": round(float(tv.rot_sigma_deg), 3) if np.isfinite(tv.rot_sigma_deg) else None,
        }
        if tv.ok and (tv.model == "rotation" or tv.t is None or np.linalg.norm(tv.t) < 1e-9):
            entry.update({"status": "failed", "reason": "no parallax (rotation-only pair)"})
        if entry["status"] != "ok":
            tried.append(entry)
            continue
        # trial registration: triangulate and measure
        rec = pycolmap.Reconstruction()
        mapper = pycolmap.IncrementalMapper(run.cache)
        mapper.begin_reconstruction(rec)
        t = np.asarray(tv.t, float).ravel()
        t = t / max(np.linalg.norm(t), 1e-12)
        rel = pycolmap.Rigid3d(pycolmap.Rotation3d(Rotation.from_matrix(tv.R).as_quat()), t)
        mapper.register_initial_image_pair(opts, prompt.image_id, v.image_id, rel)
        mapper.triangulate_image(tri, prompt.image_id)
        mapper.triangulate_image(tri, v.image_id)
        npts = rec.num_points3D()
        angle = 0.0
        if npts:
            c0 = rec.image(prompt.image_id).projection_center()
            c1 = rec.image(v.image_id).projection_center()
            xyz = np.array([p.xyz for p in rec.points3D.values()])
            r0, r1 = xyz - c0, xyz - c1
            cosang = np.sum(r0 * r1, 1) / np.maximum(np.linalg.norm(r0, axis=1) * np.linalg.norm(r1, axis=1), 1e-12)
            angle = float(np.degrees(np.median(np.arccos(np.clip(cosang, -1, 1)))))
        assert tv.R is not None  # an "ok" two-view result has a rotation
        rot = rotation_angle_deg(tv.R)
        entry.update({"points": int(npts), "median_tri_angle": round(angle, 2), "rotation": round(rot, 2)})
        tried.append(entry)
        score = npts * min(angle, 10.0)  # many points, seen under a useful angle
        if npts < mc.init_min_points or angle < mc.init_min_tri_angle:
            mapper.end_reconstruction(True)
            entry["status"] = "rejected"
            entry["reason"] = (
                f"{npts} points < {mc.init_min_points}"
                if npts < mc.init_min_points
                else f"median triangulation angle {angle:.2f} deg < {mc.init_min_tri_angle}"
            )
        elif best is None or score > best[0]:
            if best is not None:
                best[2].end_reconstruction(True)
                best[4]["status"] = "ok, not the best"
            best = (score, rec, mapper, v, entry)
        else:
            mapper.end_reconstruction(True)
            entry["status"] = "ok, not the best"
    run.report["bootstrap"] = {"tried": tried}
    if best is None:
        run.report["bootstrap"]["status"] = "failed"
        run.report["bootstrap"]["reason"] = "no bootstrap pair with the prompt: " + "; ".join(
            f"{e['view']}: {e['reason']}" for e in tried
        )
        return False
    _, run.rec, run.mapper, v, _ = best
    run.report["bootstrap"].update({"status": "ok", "view": v.name})
    sigma = best[4].get("rot_sigma_deg")
    if sigma is not None and sigma > mc.bootstrap_warn_sigma_deg:
        msg = (
            f"the bootstrap pair (prompt, {v.name}) determines its rotation poorly (1-sigma {sigma:.1f} deg > "
            f"{mc.bootstrap_warn_sigma_deg:g}): a small object or little shared surface; the poses may be wrong"
        )
        log.warning(msg)
        run.report["bootstrap"]["warning"] = msg
        run.report.setdefault("warnings", []).append(msg)
    prompt.status = "registered"
    v.status, v.reason = "registered", ""
    v.info["registered_as"] = "bootstrap"
    return True


def bootstrap(run: RunState, pair_stats: dict) -> None:
    """Start the model from the prompt and its best partner (:func:`register_initial`), bundle-adjust it and
    checkpoint; when no pair makes a model, the report is finished and a :class:`ReconstructError` says why."""
    t = time.time()
    run.stage("bootstrap")
    ok = register_initial(run, pair_stats)
    run.timed("bootstrap", t)
    if not ok:
        finalise_failures(run)
        run.write_report(finished=True)
        raise ReconstructError(run.report["bootstrap"]["reason"])
    bundle(run, None, "global bundle adjustment")
    run.mapper.filter_points(mapper_options(run))
    run.checkpoint()
