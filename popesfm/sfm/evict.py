"""Contradicted views out: a registered view whose verified matches with the other registered views mostly
disagree with the model's relative poses (a ghost registered through mirror matches before its true
neighbours were in) is taken out of the model and offered again later (``mapper.min_pair_consistency``,
``contradiction_min_matches``, ``max_evictions``); the measure itself is :mod:`popesfm.sfm.consistency`.
"""

from __future__ import annotations

import logging

from .consistency import (
    VerifiedPair,
    contradicted,
    load_verified_pairs,
    most_contradicted,
    pair_support,
)
from .run import RunState, renew_mapper
from .silhouette import silhouette_file

log = logging.getLogger(__name__)


def evict_contradicted(run: RunState, pairs: list[VerifiedPair], after: str, opts) -> list[int]:
    """Take the views whose verified matches mostly contradict the model out of it (worst first, support
    recomputed after each), so that they are offered again; returns their image ids
    (``mapper.min_pair_consistency``; ``after``: the view whose registration preceded the check).

    The prompt and the bootstrap view, which the model is built from, stay; when one of them is itself
    contradicted, its pairs are left out of the others' support (they would blame its right neighbours).
    After an eviction the IncrementalMapper is renewed on the same model (COLMAP's per-camera registration
    counts are not updated by ``deregister_frame`` alone) and the points are filtered again."""
    mc = run.cfg.mapper
    if mc.min_pair_consistency <= 0 or not pairs:
        return []
    by_id = {v.image_id: v for v in run.all}
    boot = run.report.get("bootstrap", {}).get("view")
    protected = {run.prompt.image_id} | {v.image_id for v in run.all if v.name == boot}
    out = []
    while True:
        support = pair_support(run.rec, pairs, mc.pair_max_error)
        stuck = {
            i for i in contradicted(support, mc.min_pair_consistency, mc.contradiction_min_matches) if i in protected
        }
        if stuck:
            support = pair_support(run.rec, pairs, mc.pair_max_error, exclude=stuck)
        iid = most_contradicted(support, mc.min_pair_consistency, mc.contradiction_min_matches, protected)
        if iid is None:
            break
        v, s = by_id[iid], support[iid]
        other, n_bad = s.worst()
        entry = {
            "after_registering": after,
            "agreeing": s.agreeing,
            "disagreeing": s.disagreeing,
            "worst_pair": by_id[other].name if other in by_id else "",
            "worst_pair_disagreeing": n_bad,
        }
        log.info(
            "%s: taken out of the model, %d of its %d verified matches with registered views disagree "
            "with it (%d with %s)",
            v.name,
            s.disagreeing,
            s.agreeing + s.disagreeing,
            n_bad,
            entry["worst_pair"],
        )
        run.mapper.observation_manager.deregister_frame(run.rec.image(iid).frame_id)
        v.status, v.reason = "detected", ""
        for k in ("registration_order", "silhouette_agreement", "num_points2D_with_3D", "deferred"):
            v.info.pop(k, None)
        if v.info.pop("mask_completed", None) is not None:  # completed by the pose taken out: not kept
            silhouette_file(run, v).unlink(missing_ok=True)
        v.info.setdefault("evicted", []).append(entry)
        out.append(iid)
    if out:
        run.mapper.end_reconstruction(False)
        renew_mapper(run)
        run.mapper.filter_points(opts)
    return out


def record_pair_consistency(run: RunState) -> None:
    """Each registered view's share of verified matches with the other registered views that agree with the
    final model (report: ``pair_consistency`` = [agreeing, of]; a ghost left in shows as a low share)."""
    try:
        support = pair_support(run.rec, load_verified_pairs(run.db), run.cfg.mapper.pair_max_error)
    except Exception as exc:  # a diagnostic: never breaks the run
        log.debug("pair consistency: %s", exc)
        return
    for v in run.all:
        s = support.get(v.image_id)
        if s is not None:
            v.info["pair_consistency"] = [s.agreeing, s.agreeing + s.disagreeing]
