"""Claiming an output folder: popesfm writes only into a folder it made, one run at a time.

* **Marker.** The first file a run writes into ``OUT/`` is ``OUT/.popesfm`` (JSON: format name and
  version, the popesfm version, when). Only a folder with that marker is resumed or replaced; a non-empty
  folder without it is never written to (its files are the user's).
* **What popesfm owns.** ``--overwrite`` removes only the entries popesfm writes (:data:`OWNED`); anything
  else in the folder (a user's ``notes.txt``) is left where it is.
* **One run per folder.** A run holds an exclusive OS lock (``flock``) on ``OUT/.popesfm.lock`` for its
  whole life. The kernel drops it when the process ends, however it ends, so a crashed run leaves no stale
  lock; a second run on the same folder is refused naming the holder.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import shutil
import socket
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

from .state import OutputLayout, atomic_write_json

MARKER = ".popesfm"
LOCK = ".popesfm.lock"
FORMAT = "popesfm-output"
FORMAT_VERSION = 1
# Top-level entries a run writes (besides the marker and the lock); --overwrite removes these and no others.
OWNED = ("sparse", "masks", "cache", "report.json", "points.ply", "log.txt", "export")


class OutputFolderError(RuntimeError):
    """The output folder cannot be used as asked (one-line message; the CLI's exit code 2)."""


def read_marker(root: Path) -> dict | None:
    """The marker's content, ``None`` when there is none; :class:`OutputFolderError` when it is damaged."""
    path = Path(root) / MARKER
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        data = None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise OutputFolderError(
            f"{path} is damaged (not a popesfm marker); if {root} is a popesfm output "
            f"folder, delete it by hand to start again"
        )
    if not isinstance(data.get("version"), int) or data["version"] > FORMAT_VERSION:
        raise OutputFolderError(
            f"{root} was written by a newer popesfm (output format version "
            f"{data.get('version')!r}; this one reads {FORMAT_VERSION}): use that version"
        )
    return data


def is_output_folder(root: Path) -> bool:
    """Whether ``root`` carries a readable popesfm marker."""
    try:
        return read_marker(Path(root)) is not None
    except OutputFolderError:
        return False


def _write_marker(root: Path) -> None:
    from .. import __version__

    atomic_write_json(
        root / MARKER,
        {
            "format": FORMAT,
            "version": FORMAT_VERSION,
            "popesfm": __version__,
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        },
    )


@dataclass
class OutputClaim:
    """A claimed output folder: its layout and the held lock (released by :meth:`release` or at exit)."""

    layout: OutputLayout
    lock_file: IO[str] | None = field(default=None, repr=False)
    log_handler: logging.Handler | None = field(default=None, repr=False)

    def start_log(self) -> None:
        """Append the run's log (popesfm's logger at INFO: stages, warnings, the summary) to ``OUT/log.txt``."""
        if self.log_handler is not None:
            return
        h = logging.FileHandler(self.layout.log, mode="a", encoding="utf-8")
        h.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s", "%Y-%m-%d %H:%M:%S"))
        h.setLevel(logging.INFO)
        logger = logging.getLogger("popesfm")
        if logger.getEffectiveLevel() > logging.INFO:
            logger.setLevel(logging.INFO)
        logger.addHandler(h)
        self.log_handler = h

    def record_failure(self) -> None:
        """Write the exception being handled, with its traceback, to ``OUT/log.txt`` (not to the console)."""
        if self.log_handler is not None:
            self.log_handler.handle(
                logging.getLogger("popesfm").makeRecord(
                    "popesfm", logging.ERROR, __file__, 0, "the run stopped on an unexpected error", (), sys.exc_info()
                )
            )

    def release(self) -> None:
        if self.log_handler is not None:
            logging.getLogger("popesfm").removeHandler(self.log_handler)
            self.log_handler.close()
            self.log_handler = None
        if self.lock_file is not None:
            self.lock_file.close()  # closing the descriptor drops the flock
            self.lock_file = None

    def __enter__(self) -> OutputClaim:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def _lock(root: Path) -> IO[str]:
    """Take ``root/.popesfm.lock`` exclusively (non-blocking) and record who holds it."""
    import fcntl

    path = root / LOCK
    f = open(path, "a+")  # noqa: SIM115 - held open: the lock lasts as long as the file is open
    try:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        if exc.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
            f.close()
            raise
        f.seek(0)
        holder = f.read().strip() or "another process"
        f.close()
        raise OutputFolderError(
            f"{root} is in use by another popesfm run ({holder}); wait for it to end or "
            f"stop it, or choose another --out"
        ) from None
    f.seek(0)
    f.truncate()
    cmd = " ".join(Path(a).name if i == 0 else a for i, a in enumerate(sys.argv))[:200]
    f.write(f"pid {os.getpid()} on {socket.gethostname()}, started {time.strftime('%Y-%m-%d %H:%M:%S')}: {cmd}")
    f.flush()
    return f


def _atomic_leftover(name: str) -> bool:
    """A temporary file of an atomic writer (``.report.json.XXXX.tmp``, ``.points.ply.XXXX.tmp.ply``) that an
    interrupted write left."""
    return (
        name.startswith(".")
        and name.endswith((".tmp", ".tmp.ply"))
        and any(name[1:].startswith(o + ".") for o in OWNED)
    )


def _user_entries(root: Path) -> list[str]:
    return sorted(p.name for p in root.iterdir() if p.name not in (MARKER, LOCK))


def claim_output(out: Path | str, resume: bool = False, overwrite: bool = False) -> OutputClaim:
    """Make ``out`` this run's output folder and lock it; raises :class:`OutputFolderError` (one line).

    * new or empty folder: created, marked;
    * a popesfm folder: ``resume`` continues it, ``overwrite`` removes what popesfm wrote there
      (:data:`OWNED`) and starts again; neither: refused;
    * a non-empty folder without the marker: refused whatever the flags, and nothing in it is touched.
    """
    root = Path(out)
    if root.exists() and not root.is_dir():
        raise OutputFolderError(f"output folder {root} exists and is not a folder")
    marker = read_marker(root) if root.is_dir() else None
    others = _user_entries(root) if root.is_dir() else []
    if marker is None and others:
        shown = ", ".join(others[:3]) + (", ..." if len(others) > 3 else "")
        if resume or overwrite:
            flag = "--resume" if resume else "--overwrite"
            raise OutputFolderError(
                f"{flag}: {root} is not a popesfm output folder (no {MARKER} marker; it holds "
                f"{shown}); nothing was changed in it: choose a new or empty --out"
            )
        raise OutputFolderError(f"output folder {root} exists and is not empty ({shown}); choose a new or empty --out")
    root.mkdir(parents=True, exist_ok=True)
    claim = OutputClaim(OutputLayout(root), _lock(root))
    try:
        if marker is not None and others and not (resume or overwrite):
            raise OutputFolderError(
                f"output folder {root} holds an earlier popesfm run; pass --resume to continue "
                f"it or --overwrite to start again"
            )
        if marker is not None and overwrite:
            for p in root.iterdir():
                if p.name in OWNED or _atomic_leftover(p.name):
                    if p.is_dir() and not p.is_symlink():
                        shutil.rmtree(p)
                    else:
                        p.unlink()
        if marker is None or overwrite:
            _write_marker(root)
        claim.layout.masks.mkdir(exist_ok=True)
        claim.layout.cache.mkdir(exist_ok=True)
    except BaseException:
        claim.release()
        raise
    return claim
