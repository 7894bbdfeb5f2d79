"""Keypoint quantisation: stable per-image keypoint ids for the matches of many pairs.

A matcher returns keypoints per pair; the same surface point of an image may come back from several pairs at
slightly different positions (semi-dense matchers) or at exactly the same one (sparse detectors).  As hloc does
for dense matchers, every image gets a :class:`KeypointStore` that quantises incoming keypoints: all keypoints
of one image within ``cell_size / 2`` px of an existing keypoint's anchor share its *keypoint id* (``"snap"``,
default), or all keypoints in one ``cell_size``-px cell of a fixed grid do (``"grid"``, hloc's scheme -- it
splits a point lying on a cell border in two, which breaks about a third of the tracks at 0.3 px jitter on
2-px cells).  Ids are stable for the whole run (append-only), so the same spot of image i is the same id
whichever pair it came from, and a database rebuilt with pairs appended keeps every earlier id
(:func:`popesfm.sfm.database.build_database`).  With ``cell_size=0`` keypoints are merged only when they
coincide (to 0.01 px): the setting for sparse detectors, whose keypoints repeat exactly across pairs.

Keypoint ids are the ``point2D_idx`` of the image in the COLMAP database and ``pycolmap.Reconstruction``
(``keypoints()`` row k = point2D k).

Coordinates: COLMAP pixels (top-left corner (0, 0), first pixel centre (0.5, 0.5)).  A keypoint's position
is the mean of the keypoints that fell into its cell (``position="mean"``, default) or the cell centre
(``"center"``); the mean may move by a fraction of a cell as matches arrive, the id never changes.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["KeypointStore"]

_OFF = np.int64(1 << 30)
_EXACT_RES = 100.0  # cell_size == 0: keypoints merged when equal to 1/100 px


class KeypointStore:
    """Per-image keypoints with stable integer ids (row k of :meth:`keypoints` = id k, ids only appended).

    ``quantise`` chooses how an incoming keypoint finds its id:

    * ``"snap"`` (default): it takes the id of the nearest existing keypoint whose *anchor* (the first
      position that created the id) lies within ``cell_size / 2`` px, else it creates a new id anchored at
      itself.  No cell boundaries: the same surface point, jittered by a pixel between pairs, keeps one id.
    * ``"grid"``: hloc's scheme, one id per ``cell_size`` x ``cell_size`` cell of a fixed grid (two keypoints
      on either side of a cell border get two ids).
    * ``cell_size == 0``: exact — keypoints merge only when equal to 0.01 px (sparse detectors).

    ``position``: ``"mean"`` of the keypoints that joined the id (default) or ``"center"`` (the anchor for
    ``snap``, the cell centre for ``grid``).
    """

    def __init__(self, cell_size: float = 3.0, position: str = "mean", quantise: str = "snap") -> None:
        if cell_size < 0:
            raise ValueError(f"cell_size must be >= 0, got {cell_size}")
        if position not in ("mean", "center"):
            raise ValueError(f"position must be 'mean' or 'center', got {position!r}")
        if quantise not in ("snap", "grid"):
            raise ValueError(f"quantise must be 'snap' or 'grid', got {quantise!r}")
        self.cell_size = float(cell_size)
        self.position = position
        self.quantise = quantise if cell_size > 0 else "exact"
        self._index: dict[int, int] = {}  # grid / exact: cell key -> id
        self._anchor = np.zeros((0, 2))  # id -> anchor position (first keypoint of the id)
        self._sum = np.zeros((0, 2))
        self._count = np.zeros(0, np.int64)
        self._tree: Any = None  # snap: scipy cKDTree over the anchors, rebuilt after new ids

    def __len__(self) -> int:
        return len(self._anchor)

    # ---------------------------------------------------------------- grid / exact
    def _cell_keys(self, kpts: np.ndarray) -> np.ndarray:
        c = np.round(kpts * _EXACT_RES) if self.quantise == "exact" else np.floor(kpts / self.cell_size)
        c = c.astype(np.int64)
        if np.any(np.abs(c) >= _OFF):
            raise ValueError("KeypointStore: keypoint coordinates out of range")
        return ((c[:, 0] + _OFF) << np.int64(31)) | (c[:, 1] + _OFF)

    def _ids_grid(self, kpts: np.ndarray) -> tuple[np.ndarray, list[int]]:
        keys = self._cell_keys(kpts)
        uniq, first, inv = np.unique(keys, return_index=True, return_inverse=True)
        ids_u = np.empty(len(uniq), np.int64)
        new_rows: list[int] = []
        n = len(self._anchor)
        for j in np.argsort(first, kind="stable").tolist():  # new ids in order of first appearance
            k = int(uniq[j])
            i = self._index.get(k)
            if i is None:
                i = n + len(new_rows)
                self._index[k] = i
                new_rows.append(int(first[j]))
            ids_u[j] = i
        return ids_u[inv.reshape(-1)], new_rows

    # ---------------------------------------------------------------- snap
    def _ids_snap(self, kpts: np.ndarray) -> tuple[np.ndarray, list[int]]:
        r = 0.5 * self.cell_size
        ids = np.full(len(kpts), -1, np.int64)
        n = len(self._anchor)
        if n:
            if self._tree is None:
                from scipy.spatial import cKDTree

                self._tree = cKDTree(self._anchor)
            d, j = self._tree.query(kpts, distance_upper_bound=r)
            hit = np.isfinite(d)
            ids[hit] = j[hit]
        # the rest: leader clustering among themselves (grid of r-cells over the new anchors)
        new_rows: list[int] = []
        grid: dict[tuple[int, int], list[int]] = {}
        pts = kpts.tolist()
        r2 = r * r
        for k in np.flatnonzero(ids < 0).tolist():
            x, y = pts[k]
            cx, cy = int(np.floor(x / r)), int(np.floor(y / r))
            best, bd = -1, r2
            for dx in (-1, 0, 1):
                for dy in (-1, 0, 1):
                    for a in grid.get((cx + dx, cy + dy), ()):
                        ax, ay = pts[new_rows[a]]
                        dd = (ax - x) ** 2 + (ay - y) ** 2
                        if dd <= bd:
                            best, bd = a, dd
            if best < 0:
                best = len(new_rows)
                new_rows.append(k)
                grid.setdefault((cx, cy), []).append(best)
            ids[k] = n + best
        return ids, new_rows

    # ---------------------------------------------------------------- public
    def add(self, kpts: np.ndarray) -> np.ndarray:
        """Ids (N,) of the (N, 2) keypoints, creating ids for new ones (in order of first appearance)."""
        kpts = np.asarray(kpts, dtype=np.float64).reshape(-1, 2)
        if not np.isfinite(kpts).all():
            raise ValueError("KeypointStore.add: non-finite keypoint coordinates")
        ids, new_rows = self._ids_snap(kpts) if self.quantise == "snap" else self._ids_grid(kpts)
        if new_rows:
            self._anchor = np.concatenate([self._anchor, kpts[new_rows]])
            self._sum = np.concatenate([self._sum, np.zeros((len(new_rows), 2))])
            self._count = np.concatenate([self._count, np.zeros(len(new_rows), np.int64)])
            self._tree = None
        np.add.at(self._sum, ids, kpts)
        np.add.at(self._count, ids, 1)
        return ids

    def keypoints(self) -> np.ndarray:
        """(N, 2) position of every id (row = id), COLMAP pixels."""
        if self.position == "mean" or self.quantise == "exact":
            return self._sum / np.maximum(self._count, 1)[:, None]
        if self.quantise == "snap":
            return self._anchor.copy()
        return (np.floor(self._anchor / self.cell_size) + 0.5) * self.cell_size
