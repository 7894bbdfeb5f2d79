"""What every ``popesfm`` command shares: exit codes, the one-line :class:`UserError`, the model options, the
run summary."""

from __future__ import annotations

from pathlib import Path

import click

# Exit codes (documented in docs/cli.md).
EXIT_OK = 0
EXIT_FAILURE = 1  # the job ran but failed (e.g. nothing could be registered)
EXIT_USAGE = 2  # bad arguments / bad input files
EXIT_MISSING_WEIGHTS = 3
EXIT_INTERRUPTED = 130


class UserError(click.ClickException):
    """A problem the user can fix: printed as one line, exit code ``EXIT_USAGE`` unless given."""

    def __init__(self, message: str, code: int = EXIT_USAGE):
        super().__init__(message)
        self.exit_code = code  # type: ignore[misc]  # click declares it on the class

    def show(self, file=None) -> None:  # one line, no traceback
        click.echo(f"popesfm: error: {self.format_message()}", err=True)


def model_options(fn):
    """Shared options that pick the model backends (``--matcher`` etc.) and override any config key."""
    opts = [
        click.option("--segmenter", default=None, help="segmenter backend (see `popesfm models`)"),
        click.option("--matcher", default=None, help="matcher backend (see `popesfm models`)"),
        click.option("--descriptor", default=None, help="global descriptor backend (see `popesfm models`)"),
        click.option("--device", default=None, help="auto (default: cuda if available, else cpu), cpu, cuda"),
        click.option(
            "--weights",
            "weights",
            multiple=True,
            metavar="NAME=PATH",
            help="explicit weight file for a model, e.g. --weights mobilesam=/w/mobile_sam.pt",
        ),
        click.option("--allow-download", is_flag=True, help="download missing weights (needs network)"),
        click.option(
            "--set",
            "overrides",
            multiple=True,
            metavar="SECTION.KEY=VALUE",
            help="override any config constant, e.g. --set mapper.num_neighbors=8",
        ),
    ]
    for o in reversed(opts):
        fn = o(fn)
    return fn


def build_model_config(
    model_cfg, segmenter=None, matcher=None, descriptor=None, device=None, weights=(), allow_download=False, **_ignored
):
    """Apply the shared model options to a :class:`popesfm.config.ModelConfig` (in place) and return it."""
    from ..models import weights as W

    for name, val in (("segmenter", segmenter), ("matcher", matcher), ("descriptor", descriptor), ("device", device)):
        if val:
            setattr(model_cfg, name, val)
    paths = {}
    for item in weights:
        if "=" not in item:
            raise UserError(f"--weights expects NAME=PATH, got {item!r}")
        k, v = item.split("=", 1)
        paths[k] = v
    model_cfg.weights.update(paths)
    model_cfg.allow_download = bool(allow_download or model_cfg.allow_download)
    W.set_explicit(model_cfg.weights)
    return model_cfg


def apply_cli_overrides(cfg, overrides):
    from ..config import apply_overrides

    try:
        return apply_overrides(cfg, list(overrides or ()))
    except ValueError as exc:
        raise UserError(str(exc)) from None


def disk_full(exc: BaseException, out=None) -> bool:
    """A write failed because the disk (or the quota, or the file size limit) is full."""
    import errno
    import os

    if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG):
        return True
    msg = str(exc).lower()  # SQLite (the COLMAP database) and C++ writers say it in words
    if "disk is full" in msg or "no space left" in msg:
        return True
    try:  # pycolmap's "No registered database factory succeeded" hides SQLite's reason: look at the disk
        st = os.statvfs(out)
        return st.f_bavail * st.f_frsize < (1 << 20)
    except (OSError, TypeError):
        return False


def first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


def is_finished(out: Path) -> bool:
    """Whether ``out`` holds a finished reconstruction (its report says so)."""
    import json

    try:
        return bool(json.loads((Path(out) / "report.json").read_text()).get("finished"))
    except (OSError, ValueError, AttributeError):
        return False


def print_summary(report: dict, out) -> None:
    t = report.get("totals", {})
    click.echo(
        f"registered {t.get('registered', 0)}/{t.get('views', 0)} views + prompt, "
        f"{t.get('points', 0)} points, mean track length {t.get('mean_track_length', 0):.2f}, "
        f"mean reprojection error {t.get('mean_reprojection_error', 0):.2f} px, {t.get('seconds', 0):.1f} s"
    )
    failed = [v for v in report.get("views", []) if v.get("status") != "registered"]
    for v in failed[:20]:
        click.echo(f"  {v['name']}: {v.get('status')}: {v.get('reason', '')}")
    if len(failed) > 20:
        click.echo(f"  ... {len(failed) - 20} more in {Path(out) / 'report.json'}")
    click.echo(f"output: {out}")
