"""Pairs, matches and the verified correspondence graph.

:func:`match_pairs` selects the pairs (the prompt with every view, each view with its
``mapper.num_neighbors`` most similar views by global descriptor and its ``mapper.sequential_neighbors``
in file order; pairs an earlier run's retry pass added are appended) and matches them on the object crops
(cached in ``cache/matches/``).  :func:`verify_pairs` writes the COLMAP database (quantised keypoints,
matches, two-view geometries) and loads its correspondence graph into ``run.cache``.
"""

from __future__ import annotations

import logging
import time
from collections.abc import MutableMapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..types import Matches
from .matching import MatchStore, cached_matches, match_views, select_pairs
from .run import ReconstructError, RunState
from .state import read_cached_npz

log = logging.getLogger(__name__)

PairMatches = MutableMapping[tuple[int, int], Matches]  # (i, j) view indices into ``run.all`` -> their matches


@dataclass
class PairGraph:
    """The verified correspondence graph :func:`verify_pairs` built: its database file, the cameras (by a
    view's ``camera_key``) and the statistics of each verified pair (view-index pairs, ``database.PairStats``)."""

    db_path: Path
    cameras: dict
    stats: dict


def match_pairs(run: RunState) -> MatchStore:
    """Select pairs and match them on object crops (cached). Keys are indices into ``run.all``."""
    mc = run.cfg.mapper
    active = [i for i, v in enumerate(run.all) if v.is_prompt or v.status == "detected"]
    descs = None
    k = mc.num_neighbors
    if len(active) > k + 2:
        t = time.time()
        run.stage("describe")
        dcache = run.layout.cache / "descriptors.npz"
        names = [run.all[i].name for i in active]
        d = read_cached_npz(dcache)
        if d is not None and list(d["names"]) == names:
            descs = d["desc"]
        if descs is None:
            try:
                desc = run.descriptor
                crops = [run.all[i].crop(224, mc.crop_enlarge) for i in active]
                descs = desc.embed([c.image for c in crops], [c.mask for c in crops])
                np.savez(dcache, names=np.array(names), desc=descs)
            except Exception as exc:  # descriptor unavailable: fall back to file order
                log.warning("descriptor unavailable (%s); pairing views by file order", exc)
                descs = None
        run.timed("describe", t)
    full = None
    if descs is not None:
        full = np.zeros((len(run.all), descs.shape[1]), np.float32)
        full[active] = descs
    run.descs = full
    sub_pairs = select_pairs(
        len(active), None if descs is None else descs, k, prompt_index=0, sequential=mc.sequential_neighbors
    )
    pairs = [(active[a], active[b]) for a, b in sub_pairs]
    # pairs an earlier (interrupted) run's retry pass added: appended, as then, so keypoint ids match
    seen = set(pairs)
    pairs += [p for p in saved_retry_pairs(run, active) if p not in seen]
    out = MatchStore(run.layout.cache, [v.name for v in run.all])  # on disk: only the keys in memory
    matcher = None
    turned = 0
    for n, (i, j) in enumerate(pairs):
        a, b = run.all[i], run.all[j]
        t = time.time()
        m = cached_matches(run.layout.cache, a, b)  # a damaged entry is deleted and matched again
        if m is None:
            run.stage(f"match {n + 1}/{len(pairs)}", b.name)
            matcher = matcher or run.matcher
            m = match_views(matcher, a, b, cache_dir=run.layout.cache, **mc.match_options())
        turned += m.rotation != 0
        out[(i, j)] = m
        run.timed("match", t)
    run.report["pairs"] = len(pairs)
    run.report["pairs_turned"] = int(turned)  # matched with one crop turned (the rotation search)
    return out


def retry_file(run: RunState) -> Path:
    """``cache/retry_pairs.json``: the pairs the retry pass added, in order (a resume appends them again)."""
    return run.layout.cache / "retry_pairs.json"


def saved_retry_pairs(run: RunState, active: list[int]) -> list[tuple[int, int]]:
    """The retry pairs an earlier run of this output folder added (in their order), among ``active`` views."""
    import json

    f = retry_file(run)
    if not f.is_file():
        return []
    try:
        names = json.loads(f.read_text())
    except ValueError:
        return []
    index = {run.all[i].name: i for i in active}
    out = []
    for a, b in names:
        if a in index and b in index:
            i, j = sorted((index[a], index[b]))
            out.append((i, j))
    return out


def open_graph(run: RunState, db_path: Path, cameras: dict, pair_matches: PairMatches) -> dict:
    """(Re)write the database from ``pair_matches`` (in order) and load its correspondence graph."""
    import pycolmap

    from .database import build_database

    mc = run.cfg.mapper
    if run.db is not None:
        run.db.close()
    stats = build_database(
        db_path, run.all, cameras, pair_matches, mc.cell_size, mc.min_pair_inliers, mc.pair_max_error
    )
    run.pair_stats = stats
    run.report["pair_stats"] = {
        f"{run.all[i].name}|{run.all[j].name}": [s.num_matches, s.num_inliers] for (i, j), s in stats.items()
    }
    run.db = pycolmap.Database.open(str(db_path))
    copt = pycolmap.DatabaseCacheOptions()
    copt.min_num_matches = mc.min_pair_inliers
    run.cache = pycolmap.DatabaseCache.create(run.db, copt)
    return stats


def sync_keypoints(rec, db) -> None:
    """Give every image of ``rec`` the keypoints of ``db``: the database's ids extend the model's (ids are
    only appended), so earlier observations keep their index; positions take the database's values."""
    import pycolmap

    for iid, img in rec.images.items():
        kp = np.asarray(db.read_keypoints(iid), np.float64)[:, :2]
        pts = img.points2D
        n = len(pts)
        if len(kp) < n:
            raise ReconstructError(
                f"{img.name}: the model has {n} keypoints, cache/database.db only {len(kp)}; "
                f"the cache does not belong to this model (start again with --overwrite)"
            )
        for k in range(n):
            pts[k].xy = kp[k]
        for k in range(n, len(kp)):
            pts.append(pycolmap.Point2D(kp[k]))


def verify_pairs(run: RunState, pair_matches: PairMatches) -> PairGraph:
    """One camera per ``camera_key`` (the prompt's PINHOLE), the database of ``pair_matches`` with its
    verified two-view geometries, and the correspondence graph loaded (``run.db``, ``run.cache``); each view
    matched with the prompt records ``prompt_matches`` = [matches, verified]."""
    from .database import make_camera

    t = time.time()
    run.stage("verify pairs")
    cameras: dict = {}
    for v in run.all:
        if v.camera_key not in cameras:
            cameras[v.camera_key] = make_camera(
                "PINHOLE" if v.is_prompt else run.cfg.mapper.camera_model, v.width, v.height, v.K, len(cameras) + 1
            )
    db_path = run.layout.cache / "database.db"
    stats = open_graph(run, db_path, cameras, pair_matches)
    for (i, j), s in stats.items():
        if i == 0:
            run.all[j].info["prompt_matches"] = [s.num_matches, s.num_inliers]
    run.timed("verify", t)
    return PairGraph(db_path, cameras, stats)
