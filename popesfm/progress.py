"""Progress display of a reconstruction (a rich progress bar) as an observer of the mapper.

Observers receive ``on_start(view_names, prompt_name)``, ``on_stage(view_name, stage, image=None,
mask=None)``, ``on_update(reconstruction, report)`` and ``on_finish(report)``; the live viewer is another.
"""
from __future__ import annotations

import sys


class ProgressObserver:
    """Shows views registered / total and the current stage on stderr (plain lines when not a TTY)."""

    def __init__(self, enabled: bool = True):
        self.enabled = enabled
        self.total = 0
        self._progress = None
        self._task = None
        self._last_plain = ""

    def on_start(self, view_names, prompt_name) -> None:
        self.total = len(view_names)
        if not self.enabled:
            return
        if sys.stderr.isatty():
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            self._progress = Progress(TextColumn("registered"), BarColumn(), MofNCompleteColumn(),
                                      TimeElapsedColumn(), TextColumn("{task.description}"), transient=False)
            self._progress.start()
            self._task = self._progress.add_task("start", total=self.total)
        else:
            print(f"popesfm: {self.total} views, prompt {prompt_name}", file=sys.stderr, flush=True)

    def on_stage(self, view_name, stage, image=None, mask=None) -> None:
        if not self.enabled:
            return
        text = f"{stage} {view_name}".strip()
        if self._progress is not None:
            self._progress.update(self._task, description=text)
        elif not stage.startswith(self._last_plain.split(" ")[0] or "\0"):
            self._last_plain = stage
            print(f"popesfm: {stage}", file=sys.stderr, flush=True)

    def on_update(self, rec, report) -> None:
        if not self.enabled:
            return
        reg = report.get("totals", {}).get("registered", 0)
        if self._progress is not None:
            self._progress.update(self._task, completed=reg)
        else:
            print(f"popesfm: registered {reg}/{self.total}, {report.get('totals', {}).get('points', 0)} points",
                  file=sys.stderr, flush=True)

    def on_finish(self, report) -> None:
        if self._progress is not None:
            self._progress.update(self._task, completed=report.get("totals", {}).get("registered", 0),
                                  description="done")
            self._progress.stop()
            self._progress = None


class CompositeObserver:
    """Forwards every event to several observers; one failing observer never stops the others."""

    def __init__(self, *observers):
        self.observers = [o for o in observers if o is not None]

    def _call(self, name, *args, **kwargs):
        for o in self.observers:
            fn = getattr(o, name, None)
            if fn is None:
                continue
            try:
                fn(*args, **kwargs)
            except Exception as exc:  # pragma: no cover - defensive
                print(f"popesfm: warning: {type(o).__name__}.{name}: {exc}", file=sys.stderr)

    def on_start(self, *a, **k):
        self._call("on_start", *a, **k)

    def on_stage(self, *a, **k):
        self._call("on_stage", *a, **k)

    def on_update(self, *a, **k):
        self._call("on_update", *a, **k)

    def on_finish(self, *a, **k):
        self._call("on_finish", *a, **k)
