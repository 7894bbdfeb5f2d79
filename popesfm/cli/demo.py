"""``popesfm demo`` and ``popesfm synth``: the synthetic scene with exact ground truth (popesfm/synthetic/)."""

from __future__ import annotations

from pathlib import Path

import click
import numpy as np

from .common import (
    EXIT_MISSING_WEIGHTS,
    UserError,
    apply_cli_overrides,
    build_model_config,
    first_line,
    is_finished,
    model_options,
    print_summary,
)


# --- demo -------------------------------------------------------------------------------------------
@click.command("demo")
@click.option("--out", "out", default="demo_out", show_default=True, type=click.Path(path_type=str))
@click.option("--views", default=12, show_default=True, type=int, help="views of the synthetic scene")
@click.option("--seed", default=0, show_default=True, type=int)
@click.option("--viewer", is_flag=True, help="watch it in the browser")
@click.option("--port", default=8080, show_default=True, type=int)
@model_options
def demo_cmd(out, views, seed, viewer, port, overrides, **model_kw):
    """Run the whole pipeline on the embedded default: a synthetic cluttered scene with exact ground truth.

    Generates OUT/scene (images, prompt.png, gt.json), reconstructs it into OUT/recon with the default
    offline models (the detector finds the object; the cameras' intrinsics are known, as for a calibrated
    camera), then prints the accuracy against the ground truth. Reruns reuse what is already computed.
    """
    from ..eval.reconstruction import evaluate_poses, poses_of
    from ..models.weights import MissingWeightsError
    from ..progress import ProgressObserver
    from ..sfm.config import ReconstructConfig
    from ..sfm.observer import CompositeObserver
    from ..sfm.pipeline import reconstruct
    from ..sfm.run import ReconstructError
    from ..synthetic import SceneConfig, generate_scene, load_gt

    root = Path(out)
    scene = root / "scene"
    if not (scene / "gt.json").is_file():
        click.echo(f"generating a synthetic scene with {views} views in {scene}")
        generate_scene(scene, SceneConfig(views=views, seed=seed))
    gt = load_gt(scene)
    K = np.asarray(gt["images"][0]["K"], float)
    pK = np.asarray(gt["prompt"]["K"], float)
    fmt = lambda K: f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}"  # noqa: E731
    cfg = ReconstructConfig()
    build_model_config(cfg.models, **model_kw)
    apply_cli_overrides(cfg, overrides)
    recon = root / "recon"
    live = None
    resume = recon.is_dir() and any(recon.iterdir())  # continue (or reuse) what an earlier demo left
    if resume:
        from ..sfm.outdir import MARKER, is_output_folder

        if not is_output_folder(recon):
            raise UserError(
                f"{recon} is not a popesfm output folder (no {MARKER} marker: made by an older popesfm, "
                f"or not by popesfm): delete it to run the demo again"
            )
    overwrite = False
    if resume and not is_finished(recon):
        from ..sfm.resume import cache_settings, resume_refusal
        from ..sfm.state import OutputLayout

        why = resume_refusal(OutputLayout(recon), cache_settings(cfg, None, fmt(K), fmt(pK)))
        if why:  # an interrupted demo with other options: start its reconstruction again
            click.echo(f"{why}: reconstructing again")
            resume, overwrite = False, True
    if is_finished(recon):
        click.echo(f"reusing the finished reconstruction in {recon} (delete it to run again)")
        from ..sfm.state import load_output

        try:
            rec, report = load_output(recon)
        except (FileNotFoundError, ValueError) as exc:  # e.g. sparse/ deleted by hand
            raise UserError(f"{first_line(exc)}; delete {recon} to reconstruct it again") from None
    else:
        if viewer:
            from ..viewer import LiveViewer

            live = LiveViewer(port=port)
        try:
            res = reconstruct(
                scene / "images",
                scene / "prompt.png",
                recon,
                cfg,
                intrinsics=fmt(K),
                prompt_intrinsics=fmt(pK),
                resume=resume,
                overwrite=overwrite,
                observer=CompositeObserver(ProgressObserver(), live),
            )
        except ReconstructError as exc:
            raise UserError(str(exc), code=exc.code) from None
        except MissingWeightsError as exc:
            raise UserError(str(exc), code=EXIT_MISSING_WEIGHTS) from None
        rec, report = res.reconstruction, res.report
    print_summary(report, recon)
    gt_poses = {
        im["name"]: (np.asarray(im["cam_from_object"]["R"]), np.asarray(im["cam_from_object"]["t"]))
        for im in gt["images"]
    }
    ev = evaluate_poses(poses_of(rec), gt_poses)
    click.echo("accuracy against the ground truth (gauge-free):")
    click.echo(
        f"  registered {ev['registered']}/{ev['views']}, RRA@5 {ev['RRA@5']:.3f}, RRA@15 {ev['RRA@15']:.3f}, "
        f"RTA@5 {ev['RTA@5']:.3f}, mAA@30 {ev['mAA@30']:.3f}"
    )
    if "rot_err_aligned_median" in ev:
        click.echo(
            f"  rotation error after alignment: median {ev['rot_err_aligned_median']:.2f} deg, "
            f"max {ev['rot_err_aligned_max']:.2f} deg; ATE {100 * ev['ATE_rel']:.2f} % of the camera distance"
        )
    if live is not None:
        live.wait_forever()


# --- synth (popesfm/synthetic/) -------------------------------------------------------------------
@click.command("synth")
@click.argument("out", type=click.Path(path_type=str))
@click.option("--views", default=12, show_default=True, type=click.IntRange(1, 999), help="number of image views")
@click.option("--seed", default=0, show_default=True, type=int, help="random seed (same seed: same files)")
@click.option("--width", default=640, show_default=True, type=click.IntRange(64, 4096), help="image width (px)")
@click.option("--height", default=480, show_default=True, type=click.IntRange(48, 4096), help="image height (px)")
@click.option(
    "--distractors", default=4, show_default=True, type=click.IntRange(0, 8), help="clutter objects around the target"
)
@click.option(
    "--elevation",
    default="15,60",
    show_default=True,
    metavar="MIN,MAX",
    help="camera elevation range above the ground, degrees",
)
@click.option(
    "--radius",
    default=4.0,
    show_default=True,
    type=click.FloatRange(min=1.5, max=50.0),
    help="camera distance from the target (object units; the target is about 1 unit long)",
)
@click.option("--overwrite", is_flag=True, help="write into an existing non-empty OUT (replaces the scene files)")
def synth_cmd(out, views, seed, width, height, distractors, elevation, radius, overwrite):
    """Render a synthetic scene with exact ground truth into OUT.

    One textured target box on a textured ground plane with distractor objects (partial occlusions),
    seen by --views cameras on a hemisphere around it. Writes OUT/images/000.png..., OUT/prompt.png (a tight
    crop of the target from an extra view), OUT/gt_masks/ (visible target masks) and OUT/gt.json (per view
    K and cam_from_object pose in the target's frame, boxes, the target's 3-D box). See popesfm/synthetic/files.py.
    """
    import time

    from ..synthetic import SceneConfig, generate_scene

    try:
        lo, hi = (float(v) for v in elevation.split(","))
    except ValueError:
        raise UserError(f"--elevation {elevation!r}: expected MIN,MAX in degrees, e.g. 15,60") from None
    if not 0 < lo <= hi < 90:
        raise UserError(f"--elevation {elevation}: need 0 < MIN <= MAX < 90 (degrees)")
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise UserError(f"{out} exists and is not a folder")
    if path.is_dir() and any(path.iterdir()) and not overwrite:
        raise UserError(f"{out} exists and is not empty (use --overwrite to replace the scene files)")
    try:
        cfg = SceneConfig(
            views=views,
            seed=seed,
            width=width,
            height=height,
            n_distractors=distractors,
            elevation_deg=(lo, hi),
            radius=radius,
        )
    except ValueError as exc:
        raise UserError(str(exc)) from None
    t0 = time.perf_counter()
    try:
        gt = generate_scene(path, cfg, overwrite=overwrite)
    except RuntimeError as exc:  # no view satisfies the visibility constraints
        raise UserError(str(exc)) from None
    dt = time.perf_counter() - t0
    vis = np.array([im["visible_fraction"] for im in gt["images"]])
    size = gt["object"]["size"]
    p = gt["prompt"]
    click.echo(
        f"wrote {views} views ({width}x{height}) and prompt.png ({p['width']}x{p['height']}) to {out} in {dt:.1f} s"
    )
    click.echo(
        f"  target: box {size[0]:.2f} x {size[1]:.2f} x {size[2]:.2f} object units, "
        f"{len(gt['distractors'])} distractors"
    )
    click.echo(
        f"  visible fraction of the target: min {vis.min():.2f}, median {np.median(vis):.2f}; "
        f"{int((vis < 0.98).sum())} views partially occluded"
    )
    click.echo(f"  ground truth: {path / 'gt.json'} (K, cam_from_object poses, boxes), masks in {path / 'gt_masks'}")
