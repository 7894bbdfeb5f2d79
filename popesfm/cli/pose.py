"""``popesfm pose`` and ``popesfm pose-batch``: two-view promptable pose (popesfm/pose.py)."""

from __future__ import annotations

import sys
from pathlib import Path

import click
import numpy as np

from .common import (
    EXIT_FAILURE,
    EXIT_MISSING_WEIGHTS,
    UserError,
    apply_cli_overrides,
    build_model_config,
    model_options,
)


# --- pose / pose-batch (popesfm/pose.py) ------------------------------------------------------------
def _pose_config(model_kw, overrides, object_size=None):
    from ..models.catalog import check_models
    from ..models.weights import MissingWeightsError
    from ..pose import PoseConfig

    cfg = PoseConfig()
    build_model_config(cfg.models, **model_kw)
    if object_size is not None:
        cfg.object_size = float(object_size)
    apply_cli_overrides(cfg, overrides)
    try:
        check_models(cfg.models)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    except MissingWeightsError as exc:
        raise UserError(str(exc), code=EXIT_MISSING_WEIGHTS) from None
    return cfg


def _parse_K_option(text, name):
    if not text:
        return None
    from ..io import parse_intrinsics

    try:
        return parse_intrinsics(text).K
    except ValueError as exc:
        raise UserError(f"{name}: {exc}") from None


@click.command("pose")
@click.option("--prompt", required=True, type=click.Path(path_type=str), help="image of the object (a tight crop)")
@click.option("--target", required=True, type=click.Path(path_type=str), help="image that contains the object")
@click.option(
    "--prompt-K",
    "prompt_k",
    default=None,
    metavar="FX,FY,CX,CY",
    help="prompt intrinsics (COLMAP pixel convention); default: EXIF focal, else 1.2*max(w,h), centred",
)
@click.option("--target-K", "target_k", default=None, metavar="FX,FY,CX,CY", help="target intrinsics (same rules)")
@click.option(
    "--prompt-mask",
    default=None,
    type=click.Path(path_type=str),
    help="object mask of the prompt (255 = object); default: segmented with MobileSAM",
)
@click.option(
    "--object-size", default=None, type=float, help="the object's largest 3-D extent: makes t metric (same unit)"
)
@click.option("--json", "json_out", default=None, type=click.Path(path_type=str), help="write the result as JSON")
@click.option(
    "--save-vis",
    default=None,
    type=click.Path(path_type=str),
    help="folder for pictures of the proposals, the retrieved mask and the matches",
)
@model_options
def pose_cmd(prompt, target, prompt_k, target_k, prompt_mask, object_size, json_out, save_vis, overrides, **model_kw):
    """Relative camera pose between a prompt image of an object and a target image (POPE).

    Prints R and t with X_target = R @ X_prompt + t (OpenCV camera axes; t unit-norm unless --object-size),
    the chosen box and the number of inlier matches. Exit 0 ok, 1 no reliable pose (the reason is printed).
    """
    import json

    from ..io import ImageError, load_image, load_mask
    from ..models.weights import MissingWeightsError
    from ..pose import default_K, estimate_pose, load_models, save_visualisation

    cfg = _pose_config(model_kw, overrides, object_size)
    Kp = _parse_K_option(prompt_k, "--prompt-K")
    Kt = _parse_K_option(target_k, "--target-K")
    try:
        p_img = load_image(prompt)
        t_img = load_image(target)
        mask = load_mask(prompt_mask) if prompt_mask else None
    except ImageError as exc:
        raise UserError(str(exc)) from None
    if Kp is None:
        Kp, src = default_K(p_img.shape, prompt)
        click.echo(
            f"popesfm: warning: no --prompt-K; using {src}: f={Kp[0, 0]:.1f}, c=({Kp[0, 2]:.1f}, {Kp[1, 2]:.1f})",
            err=True,
        )
    if Kt is None:
        Kt, src = default_K(t_img.shape, target)
        click.echo(
            f"popesfm: warning: no --target-K; using {src}: f={Kt[0, 0]:.1f}, c=({Kt[0, 2]:.1f}, {Kt[1, 2]:.1f})",
            err=True,
        )
    try:
        models = load_models(cfg)
    except MissingWeightsError as exc:
        raise UserError(str(exc), code=EXIT_MISSING_WEIGHTS) from None
    except ValueError as exc:
        raise UserError(str(exc)) from None
    res = estimate_pose(p_img, t_img, Kp, Kt, config=cfg, models=models, prompt_mask=mask)
    if json_out:
        Path(json_out).parent.mkdir(parents=True, exist_ok=True)
        Path(json_out).write_text(json.dumps(res.to_json(), indent=1))
    if save_vis:
        for p in save_visualisation(res, p_img, t_img, save_vis):
            click.echo(f"wrote {p}")
    if res.R is not None and res.t is not None and res.ok:
        from ..geometry.rotations import rotation_angle_deg

        ang = rotation_angle_deg(res.R)
        click.echo(
            f"status: ok ({res.model}, {res.num_inliers}/{res.num_matches} inlier matches)"
            + (f"; {res.reason}" if res.reason else "")
        )
        click.echo(f"rotation: {ang:.2f} deg; R = {np.round(res.R, 5).tolist()}")
        click.echo(f"t{' (metric)' if res.metric else ' (unit)'} = {np.round(res.t, 5).tolist()}")
    else:
        click.echo(f"status: failed: {res.reason}")
    if res.box is not None:
        what = (
            "global cosine"
            if cfg.detect.mode == "global-only" or cfg.detect.select == "subject"
            else "matches"
            if cfg.detect.mode == "whole-image"
            else "criterion"
        )
        click.echo(f"box: {[round(float(v), 1) for v in res.box]}  ({what} {res.score:.3f})")
    click.echo("seconds: " + ", ".join(f"{k} {v:.2f}" for k, v in res.seconds.items()))
    if not res.ok:
        sys.exit(EXIT_FAILURE)


@click.command("pose-batch")
@click.argument("pairs", type=click.Path(path_type=str))
@click.option("--out", "out", required=True, type=click.Path(path_type=str), help="RESULTS.json to write")
@click.option("--quiet", is_flag=True, help="no progress bar")
@model_options
def pose_batch_cmd(pairs, out, quiet, overrides, **model_kw):
    """Relative pose of every pair in PAIRS.json (format: docs/cli.md); models load once.

    A pair that fails is a result with status "failed" and its reason; the batch never stops on one pair.
    """
    from ..models.weights import MissingWeightsError
    from ..pose import load_models, read_pairs, run_pairs_file

    cfg = _pose_config(model_kw, overrides)
    try:
        read_pairs(pairs)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    try:
        models = load_models(cfg)
        rows = run_pairs_file(pairs, out, cfg, models=models, progress=not quiet)
    except MissingWeightsError as exc:
        raise UserError(str(exc), code=EXIT_MISSING_WEIGHTS) from None
    except OSError as exc:
        raise UserError(f"cannot write {out}: {exc}") from None
    n_ok = sum(r["status"] == "ok" for r in rows)
    click.echo(f"{n_ok}/{len(rows)} pairs ok; results -> {out}")
