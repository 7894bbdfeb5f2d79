"""Incremental registration: views one by one, next-best first (pycolmap's ``IncrementalMapper``: the view
seeing the most model points), by PnP (LO-RANSAC + refinement), each pose checked against the view's object
silhouette (:func:`pose_veto`; doubtful poses wait for confident ones, :func:`confident_first`), then
triangulation, local bundle adjustment, track merging and filtering, the check for contradicted views
(:mod:`popesfm.sfm.evict`), a global refinement every ``mapper.global_ba_every`` views and a checkpoint.

A view that does not register gets a precise reason (:func:`failure_reason`, :func:`finalise_failures`).
Poses follow pycolmap: ``cam_from_world`` (OpenCV axes), world = the prompt camera's frame.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from typing import TypeVar

import numpy as np

from .consistency import load_verified_pairs
from .evict import evict_contradicted
from .refine import global_refine
from .run import RunState, bundle, mapper_options, tri_options
from .silhouette import complete_mask, silhouette_agreement, silhouette_file
from .views import View

T = TypeVar("T")

log = logging.getLogger(__name__)


def register_views(run: RunState, min_agreement: float | None = None, defer: bool = True) -> None:
    """Register views one by one (next-best first), triangulate, refine, checkpoint after each.
    ``min_agreement``: the silhouette veto's threshold (default ``mapper.min_silhouette_agreement``);
    ``defer``: doubtful poses wait for confident ones (:func:`confident_first`; the main loop only)."""
    mc = run.cfg.mapper
    if min_agreement is None:
        min_agreement = mc.min_silhouette_agreement
    opts = mapper_options(run)
    tri = tri_options()
    by_id = {v.image_id: v for v in run.all}
    for v in run.all:  # a veto reason belongs to the last attempt
        v.info.pop("vetoed", None)
    confident = mc.confident_silhouette_agreement if defer and mc.defer_candidates > 0 else 0.0
    # COLMAP counts every attempt, a put-back one too, and stops offering a view after max_reg_trials:
    # the failed attempts are counted here instead (each call has a fresh IncrementalMapper, as COLMAP's count)
    failures: dict[int, int] = {}  # failed or vetoed attempts per view
    opts.max_reg_trials = 1 << 30
    fresh_completion: set[int] = set()  # views whose mask the last attempt's pose completed
    agreement: dict[int, float] = {}  # silhouette agreement of each view's last pose
    t = time.time()
    pairs = load_verified_pairs(run.db) if mc.min_pair_consistency > 0 else []
    run.timed("consistency", t)
    neighbours: dict[int, set[int]] = {}  # views each view has verified matches with
    for pr in pairs:
        neighbours.setdefault(pr.a, set()).add(pr.b)
        neighbours.setdefault(pr.b, set()).add(pr.a)
    # a view taken out waits until one more of its neighbours is registered (new evidence for PnP); one taken
    # out max_evictions times is not offered again
    waiting: dict[int, int] = {}  # view -> its registered neighbours when it was taken out

    def registered_neighbours(iid: int) -> int:
        return sum(1 for j in neighbours.get(iid, ()) if by_id[j].status == "registered")

    def may_try(iid: int) -> bool:
        v = by_id[iid]
        return (
            v.status != "registered"
            and failures.get(iid, 0) < mc.max_reg_trials
            and len(v.info.get("evicted", [])) < mc.max_evictions
            and registered_neighbours(iid) > waiting.get(iid, -1)
        )

    def attempt(iid: int) -> float | None:
        """Register ``iid`` by PnP; None when it fails or is vetoed, else its silhouette agreement."""
        v = by_id[iid]
        run.stage("register", v.name)
        if not run.mapper.register_next_image(opts, iid):
            failures[iid] = failures.get(iid, 0) + 1
            return None
        had_completion = "mask_completed" in v.info
        veto, agree = pose_veto(run, v, min_agreement)
        if veto:  # a pose that contradicts the view's object mask: undone, as COLMAP's frame filter does
            undo(iid)
            v.info["vetoed"] = veto
            failures[iid] = failures.get(iid, 0) + 1
            return None
        if not had_completion and "mask_completed" in v.info:
            fresh_completion.add(iid)
        agreement[iid] = agree if np.isfinite(agree) else pose_agreement(run, v)
        return agreement[iid]

    def undo(iid: int) -> None:
        run.mapper.observation_manager.deregister_frame(run.rec.image(iid).frame_id)
        if iid in fresh_completion:  # a silhouette completed by a pose that is put back is not kept
            fresh_completion.discard(iid)
            by_id[iid].info.pop("mask_completed", None)
            silhouette_file(run, by_id[iid]).unlink(missing_ok=True)

    since_global = 0
    while True:
        t = time.time()
        run.stage("next view")
        nxt: list[int] = [i for i in run.mapper.find_next_images(opts, False) if may_try(i)]
        picked = confident_first(nxt, attempt, undo, confident, mc.defer_candidates)
        registered_id, was_deferred = picked
        fresh_completion.clear()
        if was_deferred and registered_id is not None:
            by_id[registered_id].info["deferred"] = True
        run.timed("register", t)
        if registered_id is None:
            break
        v = by_id[registered_id]
        v.status, v.reason = "registered", ""
        v.info.pop("vetoed", None)
        v.info["silhouette_agreement"] = round(agreement[registered_id], 4)
        # the n-th registration of the run (the prompt and the bootstrap view are 1 and 2); a view taken out
        # and registered again gets a new number
        v.info["registration_order"] = 1 + max([2] + [x.info.get("registration_order", 0) for x in run.all])
        t = time.time()
        run.stage("triangulate", v.name)
        run.mapper.triangulate_image(tri, registered_id)
        run.timed("triangulate", t)
        v.info["num_points2D_with_3D"] = int(run.rec.image(registered_id).num_points3D)
        local = [registered_id] + [i for i in run.mapper.find_local_bundle(opts, registered_id)]
        bundle(run, local, "local bundle adjustment")
        run.mapper.complete_and_merge_tracks(tri)
        run.mapper.filter_points(opts)
        t = time.time()
        for out in evict_contradicted(run, pairs, v.name, opts):  # not a failed trial: offered again later
            waiting[out] = registered_neighbours(out)
        run.timed("consistency", t)
        since_global += 1
        if since_global >= mc.global_ba_every:
            global_refine(run, opts, tri)
            since_global = 0
        run.checkpoint()


def confident_first(
    candidates: Sequence[T],
    attempt: Callable[[T], float | None],
    undo: Callable[[T], None],
    confident: float,
    max_deferred: int,
) -> tuple[T | None, bool]:
    """The candidate to register now, and whether it had been put back.

    Candidates are tried in order; ``attempt(c)`` registers c and returns its silhouette agreement (None:
    no pose, nothing to undo; nan: not computable, taken as confident).  With ``confident`` > 0 and
    ``max_deferred`` > 0, a pose agreeing less is undone (``undo(c)``) and the next candidate tried, until
    ``max_deferred`` poses are put back; when none is confident, the put-back poses are tried again, best
    agreement first, and if none of them registers any more, the candidates not tried yet, without waiting
    (so a doubtful pose - an occluded view's, or a mirror match's - waits for the confident ones but is
    never lost).  Returns (None, False) when no candidate registers."""
    waiting = confident > 0 and max_deferred > 0
    deferred: list[tuple[float, int, T]] = []
    untried = list(candidates)
    while untried:
        if waiting and len(deferred) >= max_deferred:
            break
        c = untried.pop(0)
        agree = attempt(c)
        if agree is None:
            continue
        if waiting and np.isfinite(agree) and agree < confident:
            undo(c)
            deferred.append((agree, -len(deferred), c))
            continue
        return c, False
    for _agree, _order, c in sorted(deferred, reverse=True):
        if attempt(c) is not None:
            return c, True
    for c in untried:
        if attempt(c) is not None:
            return c, False
    return None, False


def pose_agreement(run: RunState, v: View) -> float:
    """Silhouette agreement of the pose ``v`` is registered at now (nan when it cannot be computed)."""
    img = run.rec.image(v.image_id)
    try:
        return silhouette_agreement(run, v, img.cam_from_world().matrix(), run.rec.camera(img.camera_id))
    except Exception as exc:  # the check must never break the run
        log.debug("silhouette agreement: %s", exc)
        return float("nan")


def pose_veto(run: RunState, v: View, min_agreement: float) -> tuple[str, float]:
    """Why the pose the mapper just registered ``v`` at must be undone (it contradicts v's object mask), or
    "", and the pose's silhouette agreement (after a completion of the mask; nan when not computed)."""
    if min_agreement <= 0:
        return "", float("nan")
    agree = pose_agreement(run, v)
    img = run.rec.image(v.image_id)
    if np.isfinite(agree) and agree < min_agreement and run.cfg.mapper.complete_masks:
        done = complete_mask(run, v, img.cam_from_world().matrix(), run.rec.camera(img.camera_id), min_agreement)
        if done is not None:
            done["agreement_before"] = round(agree, 4)
            v.info["mask_completed"] = done
            log.info(
                "%s: mask completed by the pose (%d -> %d px), agreement %.1f%% -> %.1f%%",
                v.name,
                done["area_before"],
                done["area_after"],
                100 * agree,
                100 * done["agreement_after"],
            )
            return "", float(done["agreement_after"])
    if np.isfinite(agree) and agree < min_agreement:
        return (
            f"PnP pose ({img.num_points3D} inliers) rejected: only {100 * agree:.1f}% of the model's points "
            f"project onto the object's silhouette (< {100 * min_agreement:.1f}%: a repeated "
            f"or symmetric structure matched to the wrong side, or a mask that misses part of the object)"
        ), agree
    return "", agree


def failure_reason(run: RunState, v: View) -> str:
    """A precise reason why ``v`` does not register now (numbers included)."""
    mc = run.cfg.mapper
    obs = run.mapper.observation_manager
    try:
        nvis = int(obs.num_visible_points3D(v.image_id))
    except Exception:
        nvis = -1
    try:
        ncorr = int(run.cache.correspondence_graph.num_correspondences_for_image(v.image_id))
    except IndexError:  # an image without any verified pair is not in the graph at all
        ncorr = 0
    if ncorr == 0:
        return "no verified matches with the prompt or its neighbours"
    if 0 <= nvis < mc.abs_pose_min_inliers:
        return f"PnP: {nvis} 2D-3D correspondences < {mc.abs_pose_min_inliers}"
    # enough correspondences: run PnP here to report its inliers
    try:
        import pycolmap

        pts2, pts3 = [], []
        img = run.rec.image(v.image_id)
        for idx, p2 in enumerate(img.points2D):
            for c in run.cache.correspondence_graph.extract_correspondences(v.image_id, idx):
                other = run.rec.image(c.image_id)
                if not other.has_pose:
                    continue
                q = other.points2D[c.point2D_idx]
                if q.has_point3D():
                    pts2.append(p2.xy)
                    pts3.append(run.rec.point3D(q.point3D_id).xyz)
                    break
        if len(pts2) >= 4:
            eo = pycolmap.AbsolutePoseEstimationOptions()
            eo.ransac.max_error = mc.abs_pose_max_error
            res = pycolmap.estimate_and_refine_absolute_pose(
                np.array(pts2), np.array(pts3), run.rec.camera(img.camera_id), eo
            )
            n_in = 0 if res is None else int(np.sum(res["inlier_mask"]))
            ratio = n_in / max(len(pts2), 1)
            if n_in < mc.abs_pose_min_inliers:
                return f"PnP: {n_in} inliers < {mc.abs_pose_min_inliers} (of {len(pts2)} 2D-3D correspondences)"
            if ratio < mc.abs_pose_min_inlier_ratio:
                return f"PnP: inlier ratio {ratio:.2f} < {mc.abs_pose_min_inlier_ratio} ({n_in} of {len(pts2)})"
    except Exception as exc:  # reason reporting must never break the run
        log.debug("failure reason: %s", exc)
    return f"PnP failed with {nvis} visible 3D points"


def finalise_failures(run: RunState) -> None:
    """Every view not registered at the end gets status "failed" and its precise reason (a registered view
    the last filtering left without a pose too)."""
    for v in run.views:
        if v.status == "registered":
            if run.rec is not None and not run.rec.image(v.image_id).has_pose:  # filtered out later
                v.status, v.reason = "failed", "deregistered after bundle adjustment (too few good points)"
            continue
        if v.status == "failed":
            continue
        if run.mapper is None:
            v.status, v.reason = "failed", "not reconstructed: " + run.report.get("bootstrap", {}).get("reason", "")
        else:
            v.status, v.reason = "failed", v.info.pop("vetoed", "") or failure_reason(run, v)
            if v.info.get("evicted"):
                n = len(v.info["evicted"])
                v.reason += (
                    f" (registered {n} time{'s' if n > 1 else ''} before and taken out: its verified "
                    f"matches contradicted that pose)"
                )
            if v.info.get("retry_pairs"):
                v.reason += f" (after the retry pass: matched to {v.info['retry_pairs']} more registered views)"
