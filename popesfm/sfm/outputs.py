"""The run's last stage: ``OUT/points.ply`` (:func:`write_points_ply`), the final model and the finished
report (:func:`write_outputs`, which returns the :class:`~popesfm.sfm.report.ReconstructResult`)."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from ..io import Open3DUnavailable, write_ply
from .report import ReconstructResult
from .run import RunState
from .state import write_model_atomic

log = logging.getLogger(__name__)


def write_points_ply(run: RunState) -> None:
    """``OUT/points.ply``: the model's points, coloured from the registered views (the colours are
    extracted into the model first, so the model written after this carries them too)."""
    rec = run.rec
    for iid, img in rec.images.items():
        if not img.has_pose:
            continue
        v = next(v for v in run.all if v.image_id == iid)
        try:
            rec.extract_colors_for_image(iid, str(Path(v.path).parent))
        except Exception as exc:
            log.debug("colours of %s: %s", v.name, exc)
    pts = list(rec.points3D.values())
    xyz = np.array([p.xyz for p in pts], np.float64).reshape(-1, 3)
    rgb = np.array([p.color for p in pts], np.uint8).reshape(-1, 3)
    try:
        write_ply(run.layout.ply, xyz, rgb)
    except Open3DUnavailable as exc:  # the model is still written; points.ply can be exported later
        log.warning("points.ply not written: %s", exc)


def write_outputs(run: RunState) -> ReconstructResult:
    """Write ``points.ply``, the final model and the finished report; tell the observer; the run's result."""
    run.stage("write")
    write_points_ply(run)  # extracts the points' colours first, so the model below carries them too
    write_model_atomic(run.rec, run.layout.sparse)
    run.stage("done")
    run.write_report(finished=True)
    if run.obs is not None:
        try:
            run.obs.on_update(run.rec, run.report)
            run.obs.on_finish(run.report)
        except Exception as exc:
            log.warning("viewer: %s", exc)
    reg = sum(1 for v in run.views if v.status == "registered")
    t = run.report["totals"]
    log.info("registered %d/%d views + prompt, %d points, %.1f s", reg, len(run.views), t["points"], t["seconds"])
    return ReconstructResult(run.layout.root, run.rec, run.report, reg, len(run.views))
