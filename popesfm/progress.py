"""Progress display of a reconstruction (a rich progress bar) as an observer of the mapper.

:class:`ProgressObserver` implements :class:`popesfm.sfm.observer.ObserverProtocol` structurally (no import of
``sfm``: this module sits in the bottom layer); the live viewer is another observer, and
:class:`popesfm.sfm.observer.CompositeObserver` forwards to both.
"""

from __future__ import annotations

import sys
from typing import Any


class ProgressObserver:
    """Shows views registered / total and the current stage on stderr (plain lines when not a TTY)."""

    def __init__(self, enabled: bool = True):
        self.enabled = enabled
        self.total = 0
        self._progress: Any = None  # rich.progress.Progress while a TTY shows the bar
        self._task: Any = None
        self._last_plain = ""

    def on_start(self, view_names: list[str], prompt_name: str) -> None:
        self.total = len(view_names)
        if not self.enabled:
            return
        if sys.stderr.isatty():
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            self._progress = Progress(
                TextColumn("registered"),
                BarColumn(),
                MofNCompleteColumn(),
                TimeElapsedColumn(),
                TextColumn("{task.description}"),
                transient=False,
            )
            self._progress.start()
            self._task = self._progress.add_task("start", total=self.total)
        else:
            print(f"popesfm: {self.total} views, prompt {prompt_name}", file=sys.stderr, flush=True)

    def on_stage(self, view_name: str, stage: str, image: Any = None, mask: Any = None) -> None:
        if not self.enabled:
            return
        text = f"{stage} {view_name}".strip()
        if self._progress is not None:
            self._progress.update(self._task, description=text)
        elif not stage.startswith(self._last_plain.split(" ")[0] or "\0"):
            self._last_plain = stage
            print(f"popesfm: {stage}", file=sys.stderr, flush=True)

    def on_update(self, rec: Any, report: dict) -> None:
        if not self.enabled:
            return
        reg = report.get("totals", {}).get("registered", 0)
        if self._progress is not None:
            self._progress.update(self._task, completed=reg)
        else:
            print(
                f"popesfm: registered {reg}/{self.total}, {report.get('totals', {}).get('points', 0)} points",
                file=sys.stderr,
                flush=True,
            )

    def on_finish(self, report: dict) -> None:
        if self._progress is not None:
            self._progress.update(
                self._task, completed=report.get("totals", {}).get("registered", 0), description="done"
            )
            self._progress.stop()
            self._progress = None


class CountBar:
    """A rich bar on stderr counting ``total`` steps (e.g. the pairs of ``estimate_pose_batch``), cleared when
    closed."""

    def __init__(self, total: int, description: str, unit: str = ""):
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        columns = [TextColumn(description), BarColumn(), MofNCompleteColumn(), TextColumn(unit), TimeElapsedColumn()]
        self._progress: Any = Progress(*columns, console=Console(stderr=True), transient=True)
        self._task = self._progress.add_task(description, total=total)
        self._progress.start()

    def update(self, n: int = 1) -> None:
        self._progress.advance(self._task, n)

    def close(self) -> None:
        self._progress.stop()


class BatchBar:
    """The overall bar of ``popesfm batch`` on stderr (jobs done / failed / running) with one line per
    finished job above it; plain lines only when stderr is not a TTY."""

    def __init__(self, total: int, enabled: bool = True):
        self.total, self.enabled = total, enabled
        self.done = self.failed = self.in_flight = 0
        self._progress: Any = None
        self._task: Any = None
        if enabled and sys.stderr.isatty():
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            self._progress = Progress(
                TextColumn("jobs"),
                BarColumn(),
                MofNCompleteColumn(),
                TimeElapsedColumn(),
                TextColumn("{task.description}"),
                console=Console(stderr=True),
            )
            self._progress.start()
            self._task = self._progress.add_task(self._text(), total=total)

    def _text(self) -> str:
        return f"done {self.done}, failed {self.failed}, running {self.in_flight}"

    def _refresh(self) -> None:
        if self._progress is not None:
            self._progress.update(self._task, completed=self.done + self.failed, description=self._text())

    def job_done(self, line: str, failed: bool = False) -> None:
        """A job ended: its line, and the bar counts it."""
        if failed:
            self.failed += 1
        else:
            self.done += 1
        if not self.enabled:
            return
        if self._progress is not None:
            self._progress.console.print(line, markup=False, highlight=False)
            self._refresh()
        else:
            print(line, file=sys.stderr, flush=True)

    def running(self, n: int) -> None:
        """``n`` jobs are in flight."""
        if n != self.in_flight:
            self.in_flight = n
            self._refresh()

    def close(self) -> None:
        if self._progress is not None:
            self._progress.stop()
            self._progress = None
