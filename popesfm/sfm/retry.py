"""Retry pass, after the main loop: each view that failed is matched to up to ``mapper.retry_neighbors`` more
registered views (:func:`retry_pairs`), the new pairs join the correspondence graph and registration is
tried again with the strict silhouette veto; repeated while views get added (``mapper.retry_rounds``).
"""

from __future__ import annotations

import json
import time

import numpy as np

from .matching import match_views
from .pairs import PairGraph, PairMatches, open_graph, retry_file, sync_keypoints
from .refine import global_refine
from .register import register_views
from .run import RunState, mapper_options, renew_mapper, tri_options
from .state import atomic_write_json


def retry_pairs(run: RunState, failed: list[int], matched) -> list[tuple[int, int]]:
    """New pairs for the retry pass: each failed view with up to ``retry_neighbors`` registered views it is
    not matched with yet, nearest first.  Nearest = smallest angle, seen from the object (the points'
    median), between the registered view's centre and that of the registered view the failed one shares
    the most verified matches with; without such a partner, by descriptor similarity (else file order)."""
    mc = run.cfg.mapper
    rec = run.rec
    reg = [
        i
        for i, v in enumerate(run.all)
        if v.status == "registered" and rec.exists_image(v.image_id) and rec.image(v.image_id).has_pose
    ]
    if not reg or mc.retry_neighbors <= 0:
        return []
    if rec.num_points3D() > 0:
        centre = np.median(np.array([p.xyz for p in rec.points3D.values()]), axis=0)
    else:
        centre = np.mean([rec.image(run.all[i].image_id).projection_center() for i in reg], axis=0)
    dirs = {}
    for i in reg:
        d = rec.image(run.all[i].image_id).projection_center() - centre
        dirs[i] = d / max(np.linalg.norm(d), 1e-12)
    out: list[tuple[int, int]] = []
    for f in failed:
        cand = [j for j in reg if not run.all[j].is_prompt and (min(f, j), max(f, j)) not in matched]
        if not cand:
            continue
        partners = [
            (st.num_inliers, j)
            for j in reg
            for key in [(min(f, j), max(f, j))]
            if (st := run.pair_stats.get(key)) is not None and st.num_inliers >= mc.min_pair_inliers
        ]
        if partners:
            p = max(partners)[1]
            cand.sort(key=lambda j: -float(dirs[j] @ dirs[p]))
        elif (descs := run.descs) is not None:
            cand.sort(
                key=lambda j: (
                    -float(descs[f] @ descs[j]) / max(float(np.linalg.norm(descs[f]) * np.linalg.norm(descs[j])), 1e-12)
                )
            )
        else:
            cand.sort(key=lambda j: abs(j - f))
        for j in cand[: mc.retry_neighbors]:
            key = (min(f, j), max(f, j))
            if key not in out:
                out.append(key)
    return out


def retry_failed(run: RunState, pair_matches: PairMatches, graph: PairGraph) -> None:
    """After the main loop: match the failed views to more registered views, append those pairs to the
    correspondence graph, register again; repeat while views get added (``mapper.retry_*``).
    ``pair_matches`` (the matched pairs, in order) and ``graph`` grow with the new pairs."""
    mc = run.cfg.mapper
    opts, tri = mapper_options(run), tri_options()
    log_ = run.report.setdefault("retry", [])
    for _ in range(max(0, mc.retry_rounds)):
        failed = [i for i, v in enumerate(run.all) if not v.is_prompt and v.status == "detected"]
        if not failed:
            break
        new = retry_pairs(run, failed, set(pair_matches))
        if not new:
            break
        t = time.time()
        matcher = None
        for n, (i, j) in enumerate(new):
            a, b = run.all[i], run.all[j]
            if not (run.layout.cache / "matches" / f"{a.name}__{b.name}.npz").is_file():
                run.stage(f"retry: match {n + 1}/{len(new)}", b.name)
                matcher = matcher or run.matcher
            m = match_views(matcher, a, b, cache_dir=run.layout.cache, **mc.match_options())
            run.report["pairs_turned"] = run.report.get("pairs_turned", 0) + int(m.rotation != 0)
            pair_matches[(i, j)] = m
            for k in (i, j):
                if k in failed:
                    run.all[k].info["retry_pairs"] = run.all[k].info.get("retry_pairs", 0) + 1
        run.timed("match", t)
        prev = json.loads(retry_file(run).read_text()) if retry_file(run).is_file() else []
        atomic_write_json(retry_file(run), prev + [[run.all[i].name, run.all[j].name] for i, j in new])
        t = time.time()
        run.stage("retry: verify pairs")
        run.mapper.end_reconstruction(False)  # drops the unregistered images; the next begin re-adds them
        graph.stats = open_graph(run, graph.db_path, graph.cameras, pair_matches)
        sync_keypoints(run.rec, run.db)
        renew_mapper(run)
        run.timed("verify", t)
        run.report["pairs"] = len(pair_matches)
        before = {v.name for v in run.views if v.status == "registered"}
        register_views(run, mc.retry_min_silhouette_agreement, defer=False)
        added = [v.name for v in run.views if v.status == "registered" and v.name not in before]
        log_.append(
            {
                "round": len(log_) + 1,
                "failed": [run.all[i].name for i in failed],
                "pairs": len(new),
                "registered": added,
                "seconds": round(time.time() - t, 2),
            }
        )
        if not added:
            break
        global_refine(run, opts, tri)
        run.checkpoint()
