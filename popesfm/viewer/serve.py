"""``popesfm view OUT``: serve an output folder in the browser, finished or still being written.

The folder (layout: :mod:`popesfm.sfm.state`) may be written by another process right now; an unfinished one
is re-read every ``poll_s`` seconds when its report or model files change, so it is seen growing.
"""

from __future__ import annotations

import threading
from pathlib import Path

from .live import LiveViewer
from .scene import SceneSnapshot, ViewerConfig, snapshot_from_reconstruction

__all__ = ["view_output"]


def _output_signature(out_dir: Path) -> tuple:
    from ..sfm.state import OutputLayout

    lay = OutputLayout(out_dir)
    sig: list[tuple[int, int] | None] = []
    for p in (lay.report, lay.sparse / "points3D.bin", lay.sparse / "images.bin"):
        try:
            st = p.stat()
            sig.append((st.st_mtime_ns, st.st_size))
        except FileNotFoundError:
            sig.append(None)
    return tuple(sig)


def _load_for_view(out_dir: Path) -> tuple[SceneSnapshot | None, dict]:
    """(snapshot or None when no model is written yet, report) of an output folder."""
    from ..sfm.state import load_output, read_report

    report = read_report(out_dir)
    try:
        rec, report = load_output(out_dir)
    except FileNotFoundError:
        return None, report
    return snapshot_from_reconstruction(rec, with_attributes=True), report


def view_output(
    out_dir: str | Path,
    host: str = "127.0.0.1",
    port: int = 8080,
    config: ViewerConfig | None = None,
    block: bool = True,
    verbose: bool = True,
) -> LiveViewer:
    """Serve the output folder ``out_dir`` in the browser (``popesfm view``).

    Raises ``FileNotFoundError`` (one-line message) when ``out_dir`` is not a popesfm output.  While
    ``report["finished"]`` is false the folder is re-read whenever it changes (checked every ``config.poll_s``),
    so a reconstruction running in another process is shown growing.  ``block``: serve until Ctrl-C; otherwise
    return the running :class:`LiveViewer` (call ``close()``).
    """
    out_dir = Path(out_dir)
    config = config or ViewerConfig()
    snapshot, report = _load_for_view(out_dir)  # raises FileNotFoundError for a non-output folder
    viewer = LiveViewer(host=host, port=port, config=config, out_dir=out_dir, verbose=verbose)
    prompt = (report.get("prompt") or {}).get("name", "")
    viewer.on_start([v["name"] for v in report.get("views", [])], prompt)
    if snapshot is not None:
        viewer.show_snapshot(snapshot, report, finished=bool(report.get("finished")))
    else:
        viewer.show_report(report, finished=bool(report.get("finished")))

    def watch() -> None:
        sig = _output_signature(out_dir)
        finished = bool(report.get("finished")) and snapshot is not None
        while not finished and not viewer.wait_closed(config.poll_s):
            new = _output_signature(out_dir)
            if new == sig:
                continue
            try:
                snap, rep = _load_for_view(out_dir)
            except Exception:  # a file being replaced right now: try again at the next poll
                continue
            sig = new
            done = bool(rep.get("finished"))
            if snap is not None:
                viewer.show_snapshot(snap, rep, finished=done)
                finished = done
            else:
                viewer.show_report(rep, finished=done)

    threading.Thread(target=watch, name="popesfm-view-watch", daemon=True).start()
    if block:
        viewer.wait_forever()
    return viewer
