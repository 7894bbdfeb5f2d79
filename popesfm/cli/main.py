"""The ``popesfm`` command line.

Each command is a thin layer over the library: parse options, call one entry function, print a summary.
Errors the user can fix are reported as one line (``popesfm: error: ...``) with a documented exit code
(see docs/cli.md), never as a traceback.  Shared pieces: :mod:`popesfm.cli.common`; the synthetic-scene
commands: :mod:`popesfm.cli.demo`.
"""

from __future__ import annotations

import sys
from pathlib import Path

import click

from .. import __version__
from .batch import batch_cmd
from .common import (
    EXIT_FAILURE,
    EXIT_INTERRUPTED,
    EXIT_MISSING_WEIGHTS,
    UserError,
    apply_cli_overrides,
    build_model_config,
    disk_full,
    first_line,
    model_options,
    print_summary,
)
from .demo import demo_cmd, synth_cmd
from .pose import pose_batch_cmd, pose_cmd


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="popesfm")
def main() -> None:
    """popesfm: reconstruct one object from casual photos given a single prompt image of it.

    \b
    Typical use:
      popesfm reconstruct images/ --prompt obj.png --out OUT
      popesfm pose --prompt obj.png --target view.jpg
      popesfm batch jobs.csv --out DIR
      popesfm synth /tmp/scene --views 12 --seed 3
    """


def _sigterm(signum, frame):  # SIGTERM ends a run like Ctrl-C: checkpoints stay valid, --resume continues
    raise KeyboardInterrupt


def _handle_sigterm() -> None:
    """SIGTERM as Ctrl-C. Call after importing pycolmap: its glog installs a failure handler for SIGTERM at
    import (a stack dump, then death by the signal) over Python's."""
    import signal

    try:
        signal.signal(signal.SIGTERM, _sigterm)
    except ValueError:  # not the main thread (e.g. the CLI called from a test's worker thread)
        pass


def _setup_logging() -> None:
    """popesfm's warnings (e.g. a retry after CUDA ran out of memory) as ``popesfm: warning: ...`` lines."""
    import logging

    class _Fmt(logging.Formatter):
        def format(self, record):
            return f"popesfm: {record.levelname.lower()}: {record.getMessage()}"

    logger = logging.getLogger("popesfm")
    if not logger.handlers:
        h = logging.StreamHandler(sys.stderr)
        h.setFormatter(_Fmt())
        h.setLevel(logging.WARNING)  # the INFO lines (stages) go to OUT/log.txt only
        logger.addHandler(h)
        logger.setLevel(logging.INFO)
        logger.propagate = False


def run() -> None:  # pragma: no cover - console entry used by `python -m popesfm`
    import os

    # OpenMP's default busy-wait makes small networks 10-30x slower on a busy CPU (measured); set before torch loads.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    os.environ.setdefault("GLOG_minloglevel", "1")  # COLMAP's info lines would drown the progress display

    # pycolmap's glog installs a SIGTERM failure handler when it is imported: import it once here, before
    # taking SIGTERM back, so that every command (reconstruct, demo, pose-batch, ...) ends like Ctrl-C
    import pycolmap  # noqa: F401

    _handle_sigterm()
    _setup_logging()
    try:
        rv = main(standalone_mode=False)
    except click.ClickException as exc:  # usage errors and UserError: one line, their exit code
        exc.show()
        sys.exit(exc.exit_code)
    except (KeyboardInterrupt, click.Abort):
        click.echo("popesfm: interrupted; the output folder is valid, continue with --resume", err=True)
        sys.exit(EXIT_INTERRUPTED)
    except click.exceptions.Exit as exc:
        sys.exit(exc.exit_code)
    except Exception as exc:  # a bug, not bad input: one line here, the traceback on request (and in OUT/log.txt)
        if os.environ.get("POPESFM_DEBUG"):
            raise
        click.echo(
            f"popesfm: error: unexpected {type(exc).__name__}: {first_line(exc)} (a run writes the "
            f"traceback to OUT/log.txt; POPESFM_DEBUG=1 prints it)",
            err=True,
        )
        sys.exit(EXIT_FAILURE)
    sys.exit(rv if isinstance(rv, int) else 0)


# ---------------------------------------------------------------------------------------------------
# Commands are registered below, one block each. Keep each block small: parse, call the library, print.
# ---------------------------------------------------------------------------------------------------
main.add_command(demo_cmd)
main.add_command(synth_cmd)
main.add_command(pose_cmd)
main.add_command(pose_batch_cmd)
main.add_command(batch_cmd)


# --- reconstruct ------------------------------------------------------------------------------------
@main.command("reconstruct")
@click.argument("images", type=click.Path(path_type=str))
@click.option(
    "--prompt",
    "prompt",
    required=True,
    type=click.Path(path_type=str),
    help="one image of the object (a tight crop is best)",
)
@click.option(
    "--out",
    "out",
    default="popesfm_out",
    show_default=True,
    type=click.Path(path_type=str),
    help="output folder (sparse/0, report.json, masks/, points.ply)",
)
@click.option(
    "--intrinsics",
    default=None,
    metavar="FX,FY,CX,CY",
    help="intrinsics of the views (COLMAP pixel convention); default EXIF, else 1.2*max(w,h)",
)
@click.option(
    "--prompt-intrinsics",
    default=None,
    metavar="FX,FY,CX,CY",
    help="intrinsics of the prompt image; default the views' focal and a centred principal point",
)
@click.option("--camera-model", default=None, help="camera model of the views (default SIMPLE_RADIAL)")
@click.option(
    "--masks",
    default=None,
    type=click.Path(path_type=str),
    help="folder of object masks named like the images (skips detection)",
)
@click.option("--use-background", is_flag=True, help="also match the static background (not object-centric)")
@click.option("--resume", is_flag=True, help="continue an interrupted run in --out")
@click.option("--overwrite", is_flag=True, help="start again in an existing --out")
@click.option("--viewer", is_flag=True, help="live browser viewer of the growing reconstruction")
@click.option("--host", default="127.0.0.1", show_default=True, help="viewer host")
@click.option("--port", default=8080, show_default=True, type=int, help="viewer port")
@click.option(
    "--export",
    "export_formats",
    default=None,
    metavar="FORMAT[,FORMAT]",
    help="export when done (see `popesfm export --help`), written to OUT/export/FORMAT",
)
@click.option("--quiet", is_flag=True, help="no progress bar")
@model_options
def reconstruct_cmd(
    images,
    prompt,
    out,
    intrinsics,
    prompt_intrinsics,
    camera_model,
    masks,
    use_background,
    resume,
    overwrite,
    viewer,
    host,
    port,
    export_formats,
    quiet,
    overrides,
    **model_kw,
):
    """Reconstruct the prompted object from a folder of unposed photos.

    Writes OUT/sparse/0 (pycolmap model, prompt camera = world frame), OUT/report.json (per-view status
    and reasons), OUT/masks/, OUT/points.ply. Interrupted runs continue with --resume.
    """
    from ..models.weights import MissingWeightsError
    from ..progress import ProgressObserver
    from ..sfm.config import ReconstructConfig
    from ..sfm.observer import CompositeObserver
    from ..sfm.pipeline import reconstruct
    from ..sfm.run import ReconstructError

    if resume and overwrite:
        raise UserError("--resume and --overwrite exclude each other")
    cfg = ReconstructConfig()
    build_model_config(cfg.models, **model_kw)
    if camera_model:
        cfg.mapper.camera_model = camera_model
    if use_background:
        cfg.mapper.use_background = True
    apply_cli_overrides(cfg, overrides)
    for name, val in (("--intrinsics", intrinsics), ("--prompt-intrinsics", prompt_intrinsics)):
        if val:
            from ..io import parse_intrinsics

            try:
                parse_intrinsics(val)
            except ValueError as exc:
                raise UserError(f"{name}: {exc}") from None
    live = None
    if viewer:
        from ..viewer import LiveViewer

        live = LiveViewer(host=host, port=port)
    observer = CompositeObserver(ProgressObserver(enabled=not quiet), live)
    try:
        result = reconstruct(
            images,
            prompt,
            out,
            cfg,
            intrinsics=intrinsics,
            prompt_intrinsics=prompt_intrinsics,
            masks=masks,
            resume=resume,
            overwrite=overwrite,
            observer=observer,
        )
    except ReconstructError as exc:
        raise UserError(str(exc), code=exc.code) from None
    except MissingWeightsError as exc:
        raise UserError(str(exc), code=EXIT_MISSING_WEIGHTS) from None
    except (FileNotFoundError, NotADirectoryError, PermissionError, ValueError) as exc:
        raise UserError(str(exc)) from None
    except (OSError, RuntimeError) as exc:
        if disk_full(exc, out):
            raise UserError(
                f"disk full while writing {out} ({first_line(exc)}); the previous checkpoint is "
                f"intact: free some space and run again with --resume",
                code=EXIT_FAILURE,
            ) from None
        if isinstance(exc, OSError) and exc.filename:  # e.g. an unwritable --out
            raise UserError(f"cannot write {exc.filename}: {exc.strerror or exc}", code=EXIT_FAILURE) from None
        raise
    print_summary(result.report, out)
    if export_formats:
        from ..export import ExportError, export_output

        for fmt in [f.strip() for f in export_formats.split(",") if f.strip()]:
            dest = Path(out) / "export" / fmt
            try:
                export_output(out, fmt, dest, overwrite=True)  # OUT/export/ is the run's own
            except ExportError as exc:
                raise UserError(f"export {fmt}: {exc}") from None
            click.echo(f"exported {fmt} -> {dest}")
    if live is not None:
        live.wait_forever()
    if result.num_registered == 0:
        sys.exit(EXIT_FAILURE)
    if not result.report.get("totals", {}).get("points"):  # cameras without a single 3-D point: degenerate
        click.echo(
            "popesfm: error: no 3-D point survived filtering, so the registered poses are not supported "
            "by any structure; the views probably show too little parallax (details in "
            f"{Path(out) / 'report.json'})",
            err=True,
        )
        sys.exit(EXIT_FAILURE)


# --- view -------------------------------------------------------------------------------------------
@main.command("view")
@click.argument("out", type=click.Path(path_type=str))
@click.option(
    "--host",
    default="127.0.0.1",
    show_default=True,
    help="address to serve on (0.0.0.0: reachable from other machines)",
)
@click.option(
    "--port", default=8080, show_default=True, type=int, help="port (the next free one when taken; 0: any free port)"
)
@click.option(
    "--poll", default=1.0, show_default=True, type=float, help="seconds between re-reads of an unfinished output folder"
)
def view_cmd(out, host, port, poll):
    """Open a reconstruction output folder (finished or still running) in the browser.

    Shows the point cloud, the registered cameras with thumbnails (prompt in orange) and the per-view status
    list from report.json; click a view to fly there. An unfinished folder is re-read as it grows.
    Serves until Ctrl-C.
    """
    from ..sfm.state import OutputLayout
    from ..viewer import ViewerConfig, view_output

    if not OutputLayout(Path(out)).report.is_file():
        raise UserError(f"{out} is not a popesfm output folder (no report.json)")
    if not 0 <= port <= 65535:
        raise UserError(f"--port {port}: not a port number")
    try:
        viewer = view_output(
            out, host=host, port=port, config=ViewerConfig(poll_s=max(0.1, poll)), block=False, verbose=False
        )
    except (FileNotFoundError, ValueError) as exc:
        raise UserError(str(exc)) from None
    except RuntimeError as exc:  # pycolmap could not parse the model
        raise UserError(f"cannot read the model in {out}: {str(exc).splitlines()[0] if str(exc) else exc}") from None
    except OSError as exc:
        raise UserError(f"cannot serve on {host}:{port}: {exc.strerror or exc}") from None
    click.echo(f"serving {out} at {viewer.url} (Ctrl-C to stop)")
    viewer.wait_forever()


# --- export -----------------------------------------------------------------------------------------
@main.command("export")
@click.argument("out", type=click.Path(path_type=str))
@click.option(
    "--format",
    "formats",
    required=True,
    metavar="FORMAT[,FORMAT]",
    help="colmap-bin, colmap-text, nerfstudio, instant-ngp, ply, bop, onepose (several: one subfolder of --to each)",
)
@click.option("--to", "to", required=True, type=click.Path(path_type=str), help="folder to write to")
@click.option(
    "--frame",
    type=click.Choice(["prompt", "canonical"]),
    default="prompt",
    show_default=True,
    help="prompt: the prompt camera's frame; canonical: origin at the object's robust centre, "
    "PCA axes, unit = its diameter",
)
@click.option(
    "--object-size",
    type=float,
    default=None,
    metavar="METRES",
    help="the object's diameter in metres: metric units (BOP in mm)",
)
@click.option(
    "--keep-coords",
    is_flag=True,
    help="nerfstudio / instant-ngp: keep the frame's axes (no z-up turn, no recentring/rescaling)",
)
@click.option("--voxel-size", type=float, default=None, help="ply: voxel downsampling, in the frame's units")
@click.option(
    "--copy-images/--link-images",
    "copy_images",
    default=True,
    show_default=True,
    help="copy the images into --to or symlink them",
)
@click.option(
    "--include-prompt", is_flag=True, help="also export the prompt crop as a view (COLMAP exports always contain it)"
)
@click.option("--alpha-masks", is_flag=True, help="instant-ngp: RGBA images with the object mask as alpha")
@click.option("--aabb-scale", type=int, default=None, help="instant-ngp: aabb_scale (default 32)")
@click.option("--obj-id", type=int, default=None, help="bop: object id (default 1)")
@click.option(
    "--overwrite",
    is_flag=True,
    help="write into a non-empty --to: replace the files the export writes, keep the others",
)
def export_cmd(
    out,
    formats,
    to,
    frame,
    object_size,
    keep_coords,
    voxel_size,
    copy_images,
    include_prompt,
    alpha_masks,
    aabb_scale,
    obj_id,
    overwrite,
):
    """Export a reconstruction output folder OUT to the formats other tools read.

    Conventions of every format (axes, units, file layout) are in docs/formats.md. Poses are the model's
    cam_from_world moved into the chosen frame; the frame, units and scale are recorded in
    export_info.json next to the exported files.
    """
    from ..export import FORMAT_OPTIONS, ExportError, export_output, parse_formats

    try:
        fmts = parse_formats(formats)
    except ExportError as exc:
        raise UserError(str(exc)) from None
    wanted = {
        "keep_coords": keep_coords or None,
        "voxel_size": voxel_size,
        "link_images": (not copy_images) or None,
        "include_prompt": include_prompt or None,
        "alpha_masks": alpha_masks or None,
        "aabb_scale": aabb_scale,
        "obj_id": obj_id,
    }
    opts = {}
    for k, v in wanted.items():
        if v is None:
            continue
        if not any(k in FORMAT_OPTIONS[f] for f in fmts):
            flag = "--" + k.replace("_", "-")
            raise UserError(f"{flag} does not apply to {', '.join(fmts)}")
        opts[k] = v
    try:
        results = export_output(out, fmts, to, frame=frame, object_size=object_size, overwrite=overwrite, **opts)
    except (ExportError, FileNotFoundError, NotADirectoryError, PermissionError) as exc:
        raise UserError(str(exc)) from None
    for f, r in results.items():
        extra = ", ".join(f"{k} {v}" for k, v in r.items() if k != "path")
        click.echo(f"{f}: {r.get('path')}" + (f" ({extra})" if extra else ""))


# --- models -----------------------------------------------------------------------------------------
@main.command("models")
@click.option("--json", "as_json", is_flag=True, help="print the table as JSON")
@click.option(
    "--weights",
    "weights",
    multiple=True,
    metavar="NAME=PATH",
    help="explicit weight file to take into account, e.g. --weights loftr=/w/loftr_outdoor.ckpt",
)
def models_cmd(as_json, weights):
    """List every model backend, whether its weights are available here, and from where."""
    import json

    from ..config import ModelConfig
    from ..models.catalog import backend_rows

    build_model_config(ModelConfig(), weights=weights)
    rows, notes = backend_rows()
    if as_json:
        click.echo(json.dumps({"backends": rows, "notes": notes}, indent=2))
        return
    from rich import box
    from rich.console import Console
    from rich.table import Table

    table = Table(title="popesfm model backends (* = default; --json for full paths)", box=box.SIMPLE_HEAD)
    for col in ("kind", "name", "default", "weights", "from", "description"):
        table.add_column(col, overflow="fold")
    for r in rows:
        avail = ("yes" if r["available"] else "no") if r["weights"] else "none needed"
        source = str(r["source"]).split(": ", 1)[0]  # the place, without the path or the how-to
        table.add_row(r["kind"], r["name"], "*" if r["default"] else "", avail, source, str(r["description"]))
    console = Console(width=max(120, Console().width))
    console.print(table)
    for n in notes:
        console.print(f"note: {n}")
    missing = [r["name"] for r in rows if not r["available"]]
    if missing:
        console.print(
            "weights of " + ", ".join(missing) + " are not on this machine: pass --weights NAME=PATH, "
            "set POPESFM_WEIGHTS_DIR, or use --allow-download where there is network."
        )
