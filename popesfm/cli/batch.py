"""``popesfm batch``: many objects at once on Ray (popesfm/batch.py)."""

from __future__ import annotations

import sys

import click

from .common import (
    EXIT_FAILURE,
    EXIT_MISSING_WEIGHTS,
    UserError,
    apply_cli_overrides,
    build_model_config,
    model_options,
)


@click.command("batch")
@click.argument("jobs", type=click.Path(path_type=str))
@click.option(
    "--out",
    "out",
    required=True,
    type=click.Path(path_type=str),
    help="folder of the jobs' output folders (DIR/NAME/) and summary.csv / summary.json",
)
@click.option(
    "--address",
    default=None,
    metavar="auto|HOST:PORT|ray://HOST:PORT",
    help="a running Ray cluster (paths must be visible to its workers); default: a local Ray on this machine",
)
@click.option(
    "--num-cpus",
    default=None,
    type=click.IntRange(min=1),
    help="CPUs of the local Ray (default: all cores); not with --address",
)
@click.option(
    "--cpus-per-job", default=1.0, show_default=True, type=click.FloatRange(min=0, min_open=True), help="CPUs per job"
)
@click.option(
    "--gpus-per-job",
    default=0.0,
    show_default=True,
    type=click.FloatRange(min=0),
    help="GPUs per job (a fraction shares a GPU)",
)
@click.option("--resume", is_flag=True, help="skip the finished jobs of an earlier batch in --out, continue the others")
@click.option("--quiet", is_flag=True, help="no progress bar and no per-job lines")
@model_options
def batch_cmd(jobs, out, address, num_cpus, cpus_per_job, gpus_per_job, resume, quiet, overrides, **model_kw):
    """Reconstruct many objects, one `reconstruct` per job, on Ray.

    JOBS is a CSV `name,images,prompt[,intrinsics][,masks]` (paths relative to the CSV) or a folder of case
    folders, each `images/` + `prompt.png` [+ `intrinsics.txt`] [+ `masks/`]. Job NAME writes DIR/NAME/ as
    `popesfm reconstruct --out DIR/NAME` would; DIR/summary.csv and DIR/summary.json list every job
    (status finished | failed, registered, total, points, seconds, reason). Exit 0 when every job
    finished, 1 when any failed.
    """
    from ..batch import BatchError, read_jobs, run_batch
    from ..models.weights import MissingWeightsError
    from ..sfm.config import ReconstructConfig
    from ..sfm.run import ReconstructError

    if num_cpus is not None and address is not None:
        raise UserError("--num-cpus sizes the local Ray; a cluster given with --address has its own")
    cfg = ReconstructConfig()
    build_model_config(cfg.models, **model_kw)
    apply_cli_overrides(cfg, overrides)
    try:
        job_list = read_jobs(jobs)
        results = run_batch(
            job_list,
            out,
            cfg,
            address=address,
            cpus_per_job=cpus_per_job,
            gpus_per_job=gpus_per_job,
            resume=resume,
            num_cpus=num_cpus,
            progress=not quiet,
        )
    except BatchError as exc:
        raise UserError(str(exc)) from None
    except ReconstructError as exc:
        raise UserError(str(exc), code=exc.code) from None
    except MissingWeightsError as exc:
        raise UserError(str(exc), code=EXIT_MISSING_WEIGHTS) from None
    failed = [r for r in results if not r.ok]
    click.echo(
        f"{len(results) - len(failed)} of {len(results)} jobs finished, {len(failed)} failed; "
        f"summary: {out}/summary.csv, {out}/summary.json"
    )
    if failed:
        sys.exit(EXIT_FAILURE)
