"""What the reconstruction tells whoever watches it: the observer protocol of the mapper.

The mapper calls an observer while it works; the progress bar (:mod:`popesfm.progress`) and the live
viewer (:mod:`popesfm.viewer`) are observers, :class:`CompositeObserver` forwards to several.  This
module imports nothing of popesfm, so any layer may implement the protocol.
"""

from __future__ import annotations

import sys
from typing import Any, Protocol, runtime_checkable

import numpy as np

__all__ = ["ObserverProtocol", "ReconstructionObserver", "CompositeObserver"]


@runtime_checkable
class ObserverProtocol(Protocol):
    """Structural type of an observer (any object with these four methods will do)."""

    def on_start(self, view_names: list[str], prompt_name: str) -> None: ...

    def on_stage(
        self, view_name: str, stage: str, image: np.ndarray | None = None, mask: np.ndarray | None = None
    ) -> None: ...

    def on_update(self, rec: Any, report: dict) -> None: ...

    def on_finish(self, report: dict) -> None: ...


class ReconstructionObserver:
    """What the mapper tells whoever watches it.  Every method is a no-op here; subclass and override.

    Calls come from the mapper's thread and must return quickly (an observer must not slow the run).  The mapper
    does not mutate the objects it passes *during* a call; it may mutate them afterwards, so an observer copies
    what it keeps.

    * ``on_start(view_names, prompt_name)``: once, before any work; the input views' file names (prompt excluded)
      and the prompt's image name (its name in the model).
    * ``on_stage(view_name, stage, image=None, mask=None)``: the mapper started a stage on a view (free-form
      stage names, e.g. ``"detect"``, ``"match"``, ``"pnp"``, ``"triangulate"``, ``"bundle"``).  ``image``: (H, W, 3)
      uint8 RGB; ``mask``: (H, W) bool, the retrieved object mask, same size as ``image``.
    * ``on_update(rec, report)``: the model changed (after a view is registered, after bundle adjustment ...).
      ``rec``: ``pycolmap.Reconstruction`` with poses ``cam_from_world`` (OpenCV axes); ``report``: the
      report.json dict (schema in :mod:`popesfm.sfm.state`).
    * ``on_finish(report)``: once, at the end (also after a failure); the model last passed to ``on_update`` is
      final.
    """

    def on_start(self, view_names: list[str], prompt_name: str) -> None:
        pass

    def on_stage(
        self, view_name: str, stage: str, image: np.ndarray | None = None, mask: np.ndarray | None = None
    ) -> None:
        pass

    def on_update(self, rec: Any, report: dict) -> None:
        pass

    def on_finish(self, report: dict) -> None:
        pass


class CompositeObserver:
    """Forwards every event to several observers; one failing observer never stops the others."""

    def __init__(self, *observers: ObserverProtocol | None):
        self.observers = [o for o in observers if o is not None]

    def _call(self, name: str, *args: Any, **kwargs: Any) -> None:
        for o in self.observers:
            fn = getattr(o, name, None)
            if fn is None:
                continue
            try:
                fn(*args, **kwargs)
            except Exception as exc:  # pragma: no cover - defensive
                print(f"popesfm: warning: {type(o).__name__}.{name}: {exc}", file=sys.stderr)

    def on_start(self, *a: Any, **k: Any) -> None:
        self._call("on_start", *a, **k)

    def on_stage(self, *a: Any, **k: Any) -> None:
        self._call("on_stage", *a, **k)

    def on_update(self, *a: Any, **k: Any) -> None:
        self._call("on_update", *a, **k)

    def on_finish(self, *a: Any, **k: Any) -> None:
        self._call("on_finish", *a, **k)
