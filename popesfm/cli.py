"""The ``popesfm`` command line.

Each command is a thin layer over the library: parse options, call one entry function, print a summary.
Errors the user can fix are reported as one line (``popesfm: error: ...``) with a documented exit code
(see docs/cli.md), never as a traceback.
"""
from __future__ import annotations

import sys

import click

from . import __version__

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
        self.exit_code = code

    def show(self, file=None) -> None:  # one line, no traceback
        click.echo(f"popesfm: error: {self.format_message()}", err=True)


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="popesfm")
def main() -> None:
    """popesfm: reconstruct one object from casual photos given a single prompt image of it.

    \b
    Typical use:
      popesfm reconstruct images/ --prompt obj.png --out OUT
      popesfm pose --prompt obj.png --target view.jpg
      popesfm synth /tmp/scene --views 12 --seed 3
    """


def run() -> None:  # pragma: no cover - console entry used by `python -m popesfm`
    try:
        main(standalone_mode=True)
    except KeyboardInterrupt:
        click.echo("popesfm: interrupted", err=True)
        sys.exit(EXIT_INTERRUPTED)


# ---------------------------------------------------------------------------------------------------
# Commands are registered below, one block each. Keep each block small: parse, call the library, print.
# ---------------------------------------------------------------------------------------------------
