"""The incremental object reconstruction: ``popesfm reconstruct images/ --prompt obj.png``.

:func:`reconstruct` runs these stages in order, each a module of :mod:`popesfm.sfm`::

    inputs     views + intrinsics priors, duplicates, unreadable files        (inputs)
    masks      per view: segment -> retrieve -> subject, or --masks           (masks: detect.Detector)   [cached]
    pairs      prompt x every view + each view x its k most similar views, matched on the object crops
               and verified into the correspondence graph                     (pairs, matching, database) [cached]
    bootstrap  POPE two-view pose prompt <-> best view, triangulate           (bootstrap; or resume)
    register   { next-best view -> PnP -> silhouette veto (doubtful poses wait for confident ones)
                 -> triangulate -> local GTSAM BA -> filter -> contradicted views out -> checkpoint }
                                                                              (register, silhouette, evict)
    retry      failed views x more registered views: match, append to the graph, register again (retry) [cached]
    refine     global GTSAM BA, retriangulate, filter; final polish           (refine)
    report     failure reasons, points.ply, the model and report.json         (register, outputs, report)

The correspondence graph, next-best-view selection (most visible 3-D points), PnP registration
(LO-RANSAC + refinement, as ``pycolmap.estimate_and_refine_absolute_pose``), track continuation,
merging and filtering are pycolmap's ``IncrementalMapper``; bundle adjustment is GTSAM
(:mod:`popesfm.geometry.bundle`).  Views that fail are retried each time the model has grown (up to
``max_reg_trials`` failed attempts; a pose put back to wait for confident ones is not a failure, see
:func:`popesfm.sfm.register.confident_first`); after the main loop the retry pass matches them to more
registered views and tries again (``retry_rounds``, ``retry_neighbors``); a view that still fails keeps a
precise reason.

Poses in the output follow pycolmap: ``cam_from_world`` (OpenCV axes); the world frame is the prompt
camera's frame (its pose is the identity) and the unit of length is the distance between the prompt
camera and the first registered view unless ``object_size`` is given.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

from .bootstrap import bootstrap, centre_prompt_camera
from .config import ReconstructConfig, config_dict
from .evict import record_pair_consistency
from .inputs import Inputs, input_digests, read_inputs
from .masks import detect_objects, require_detections
from .outdir import OutputFolderError, claim_output
from .outputs import write_outputs
from .pairs import match_pairs, verify_pairs
from .refine import global_refine, polish
from .register import finalise_failures, register_views
from .report import ReconstructResult
from .resume import (
    cache_settings,
    check_cache_settings,
    finished_result,
    previous_report,
    resume_model,
)
from .retry import retry_failed
from .run import ReconstructError, RunState
from .state import DamagedOutputError, OutputLayout

log = logging.getLogger(__name__)


def reconstruct(
    images: str | Path,
    prompt: str | Path,
    out: str | Path,
    config: ReconstructConfig | None = None,
    *,
    intrinsics: str | None = None,
    prompt_intrinsics: str | None = None,
    masks: str | Path | None = None,
    resume: bool = False,
    overwrite: bool = False,
    observer=None,
    progress: bool = False,
) -> ReconstructResult:
    """Reconstruct the prompted object from a folder of images; writes ``out/`` (see popesfm.sfm.state).

    ``intrinsics`` / ``prompt_intrinsics``: ``"fx,fy,cx,cy"`` (COLMAP pixel convention); without them a
    prior (EXIF, else focal 1.2 * max(w, h)) is used and refined.  ``masks``: a folder of object masks
    (same names as the images) that replaces detection.  Returns the pycolmap model whose poses are
    ``cam_from_world`` with the prompt camera at the identity.
    """
    cfg = checked_config(config)
    inputs = read_inputs(images, prompt, intrinsics, prompt_intrinsics, masks)  # a bad input writes nothing
    try:
        claim = claim_output(out, resume, overwrite)
    except OutputFolderError as exc:
        raise ReconstructError(str(exc), code=2) from None
    try:
        claim.start_log()
        log.info(
            "popesfm reconstruct %s --prompt %s --out %s (%d views%s)",
            inputs.images,
            inputs.prompt.path,
            out,
            len(inputs.views),
            ", resumed" if resume else "",
        )
        return run_stages(claim.layout, cfg, inputs, resume, observer)
    except DamagedOutputError as exc:
        raise ReconstructError(str(exc), code=2) from None
    except Exception:
        if not isinstance(sys.exc_info()[1], ReconstructError):
            claim.record_failure()
        raise
    finally:
        claim.release()


def run_stages(
    layout: OutputLayout, cfg: ReconstructConfig, inputs: Inputs, resume: bool, observer=None
) -> ReconstructResult:
    """The stages of :func:`reconstruct`, in its claimed (marked, locked) output folder ``layout``."""
    settings = cache_settings(
        cfg,
        inputs.masks,
        inputs.intrinsics,
        inputs.prompt_intrinsics,
        input_digests(inputs.prompt, inputs.views, inputs.masks),
    )
    check_cache_settings(layout, settings, resume)  # a resume with other inputs or settings is refused
    for w in inputs.warnings:
        log.warning(w)
    prev = previous_report(layout, resume)
    done = finished_result(layout, prev, len(inputs.views), observer)
    if done is not None:  # the same inputs and settings, already finished: nothing to redo
        return done
    run = start_run(layout, cfg, inputs, prev, observer)
    detect_objects(run, inputs.masks)  # masks: the object in every view
    require_detections(run)
    pair_matches = match_pairs(run)  # pairs, matched on the object crops
    centre_prompt_camera(run, pair_matches)
    graph = verify_pairs(run, pair_matches)  # two-view geometry -> correspondence graph
    if not (resume and resume_model(run, prev)):
        bootstrap(run, graph.stats)  # prompt + best partner
    register_views(run)  # the incremental loop
    global_refine(run)
    retry_failed(run, pair_matches, graph)  # failed views against more registered views
    if run.rec.num_reg_images() > 2:
        global_refine(run)
    polish(run)
    record_pair_consistency(run)  # verification, for the report
    finalise_failures(run)
    return write_outputs(run)  # points.ply, sparse/0, report.json


def checked_config(config: ReconstructConfig | None) -> ReconstructConfig:
    """``config`` (default: :class:`ReconstructConfig`), checked before anything is written: a bad value, a
    misspelt backend or a missing GPU is a :class:`ReconstructError` (code 2) and leaves no output folder."""
    cfg = config or ReconstructConfig()
    try:
        cfg.check()
    except ValueError as exc:
        raise ReconstructError(f"bad configuration: {exc}", code=2) from None
    from ..models.catalog import check_models

    try:
        check_models(cfg.models)
    except ValueError as exc:
        raise ReconstructError(str(exc), code=2) from None
    return cfg


def start_run(layout: OutputLayout, cfg: ReconstructConfig, inputs: Inputs, prev: dict, observer=None) -> RunState:
    """A :class:`RunState` for ``inputs`` in ``layout`` (``prev``: the report of the run a resume continues,
    else {}); its report starts with the inputs and settings, and the observer hears of the views."""
    run = RunState(layout, cfg, observer)
    if prev:
        run.report["previous_seconds"] = float(prev.get("totals", {}).get("seconds", 0.0))
        run.report["resumed"] = int(prev.get("resumed", 0))
    p, views = inputs.prompt, inputs.views
    run.prompt, run.views, run.all = p, views, [p] + views
    run.report.update(
        {
            "images_dir": str(inputs.images),
            "unreadable": inputs.problems,
            "warnings": inputs.warnings,
            "config": config_dict(cfg),
            "intrinsics": {"views": sorted({v.intrinsics_source for v in views}), "prompt": p.intrinsics_source},
        }
    )
    if observer is not None:
        try:
            observer.on_start([v.name for v in views], p.name)
        except Exception as exc:
            log.warning("viewer: %s", exc)
    return run
