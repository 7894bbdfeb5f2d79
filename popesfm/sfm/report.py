"""The run's outputs: ``report.json``'s contents (:func:`update_report`), ``points.ply``
(:func:`write_points_ply`), and the final write of the model and report (:func:`write_outputs`, which
returns the :class:`ReconstructResult`).  The report's schema is in :mod:`popesfm.sfm.state`."""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from ..io import atomic_write_bytes
from .state import write_model_atomic
from .views import View

if TYPE_CHECKING:
    import pycolmap

    from .run import RunState

log = logging.getLogger(__name__)


@dataclass
class ReconstructResult:
    """Summary of a run. ``reconstruction`` is the pycolmap model (cam_from_world poses, prompt frame)."""

    out_dir: Path
    reconstruction: pycolmap.Reconstruction
    report: dict
    num_registered: int
    num_views: int

    @property
    def ok(self) -> bool:
        return self.num_registered >= 1


def view_entry(v: View) -> dict:
    """A view's entry of ``report["views"]``: name, status, reason and its numbers."""
    e = {"name": v.name, "status": v.status, "reason": v.reason}
    e.update(v.info)
    return e


def update_report(run: RunState, finished: bool = False) -> None:
    """Bring ``run.report`` up to date: the prompt, every view's entry, the totals (model size, seconds)."""
    rec = run.rec
    reg = sum(1 for v in run.views if v.status == "registered")
    totals = {"registered": reg, "views": len(run.views), "points": 0, "mean_track_length": 0.0,
              "mean_reprojection_error": 0.0, "seconds": round(time.time() - run.t0 + run.report.get(
                  "previous_seconds", 0.0), 2), "stage_seconds": {k: round(v, 2) for k, v in run.seconds.items()}}
    if rec is not None and rec.num_points3D() > 0:
        totals["points"] = int(rec.num_points3D())
        totals["mean_track_length"] = round(float(rec.compute_mean_track_length()), 3)
        totals["mean_reprojection_error"] = round(float(rec.compute_mean_reprojection_error()), 4)
    run.report.update({
        "version": 1,
        "images_dir": str(Path(run.report["images_dir"]).resolve()),
        "prompt": {"name": run.prompt.name, "path": str(Path(run.prompt.path).resolve()),
                   "status": run.prompt.status, "intrinsics": run.prompt.intrinsics_source,
                   **({"pair_consistency": run.prompt.info["pair_consistency"]}
                      if "pair_consistency" in run.prompt.info else {})},
        "views": [view_entry(v) for v in run.views] + run.report.get("unreadable", []),
        "totals": totals,
        "finished": finished,
    })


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
    tmp = run.layout.ply.with_name(".points.tmp.ply")
    rec.export_PLY(str(tmp))
    atomic_write_bytes(run.layout.ply, tmp.read_bytes())
    tmp.unlink(missing_ok=True)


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
