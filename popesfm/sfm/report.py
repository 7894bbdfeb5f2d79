"""``report.json``'s contents (:func:`update_report`; the schema is in :mod:`popesfm.sfm.state`) and the
summary a run returns (:class:`ReconstructResult`)."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from .views import View

if TYPE_CHECKING:
    import pycolmap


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


def update_report(
    report: dict,
    prompt: View,
    views: list[View],
    rec: pycolmap.Reconstruction | None,
    started: float,
    seconds: dict[str, float],
    finished: bool = False,
) -> None:
    """Bring ``report`` (report.json's dict) up to date: the prompt, every view's entry, the totals (model
    size; seconds since ``started`` plus an earlier run's, per stage from ``seconds``)."""
    reg = sum(1 for v in views if v.status == "registered")
    totals = {
        "registered": reg,
        "views": len(views),
        "points": 0,
        "mean_track_length": 0.0,
        "mean_reprojection_error": 0.0,
        "seconds": round(time.time() - started + report.get("previous_seconds", 0.0), 2),
        "stage_seconds": {k: round(v, 2) for k, v in seconds.items()},
    }
    if rec is not None and rec.num_points3D() > 0:
        totals["points"] = int(rec.num_points3D())
        totals["mean_track_length"] = round(float(rec.compute_mean_track_length()), 3)
        totals["mean_reprojection_error"] = round(float(rec.compute_mean_reprojection_error()), 4)
    report.update(
        {
            "version": 1,
            "images_dir": str(Path(report["images_dir"]).resolve()),
            "prompt": {
                "name": prompt.name,
                "path": str(Path(prompt.path).resolve()),
                "status": prompt.status,
                "intrinsics": prompt.intrinsics_source,
                **({"pair_consistency": prompt.info["pair_consistency"]} if "pair_consistency" in prompt.info else {}),
            },
            "views": [view_entry(v) for v in views] + report.get("unreadable", []),
            "totals": totals,
            "finished": finished,
        }
    )
