"""Global refinement: bundle adjustment of the whole model, retriangulation, track merging and filtering
(:func:`global_refine`), and the final polish that drops the observations beyond
``mapper.final_max_reproj_error`` and adjusts again (:func:`polish`)."""

from __future__ import annotations

from .run import RunState, bundle, mapper_options, tri_options


def global_refine(run: RunState, opts=None, tri=None) -> None:
    """Global bundle adjustment, then retriangulate, merge tracks and filter (``opts`` / ``tri``: the pycolmap
    mapper / triangulator options, by default those of ``run``'s settings)."""
    opts = mapper_options(run) if opts is None else opts
    tri = tri_options() if tri is None else tri
    bundle(run, None, "global bundle adjustment")
    run.mapper.retriangulate(tri)
    run.mapper.complete_and_merge_tracks(tri)
    run.mapper.filter_points(opts)


def polish(run: RunState) -> None:
    """``mapper.final_max_reproj_error``: drop the observations beyond it, bundle-adjust, twice."""
    limit = run.cfg.mapper.final_max_reproj_error
    if limit <= 0 or run.rec.num_reg_images() < 3:
        return
    opts = mapper_options(run)
    opts.filter_max_reproj_error = limit
    before = run.rec.compute_num_observations()
    for _ in range(2):
        run.mapper.filter_points(opts)
        bundle(run, None, "final bundle adjustment")
    run.mapper.filter_points(opts)
    run.report["polish"] = {
        "max_reproj_error": limit,
        "observations_before": int(before),
        "observations_after": int(run.rec.compute_num_observations()),
    }
