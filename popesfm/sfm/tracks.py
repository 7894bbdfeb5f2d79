"""Keypoint quantisation and track building for semi-dense (and sparse) matches.

Semi-dense matchers (LoFTR, XFeat*, ...) return keypoints that differ from pair to pair, so the same surface
point never gets the same keypoint twice and tracks never grow past two views.  As hloc does for dense
matchers, every image gets a :class:`KeypointStore` that quantises incoming keypoints: all keypoints of one
image within ``cell_size / 2`` px of an existing keypoint's anchor share its *keypoint id* (``"snap"``,
default), or all keypoints in one ``cell_size``-px cell of a fixed grid do (``"grid"``, hloc's scheme — it
splits a point lying on a cell border in two, which breaks about a third of the tracks at 0.3 px jitter on
2-px cells).  Ids are stable for the whole run (append-only), so the same spot of image i is the same id
whichever pair it came from.  With ``cell_size=0`` keypoints are merged only when they coincide (to 0.01 px):
the setting for sparse detectors, whose keypoints repeat exactly across pairs.

:class:`TrackGraph` holds one store per image and the de-duplicated two-view correspondences (keypoint-id
pairs).  :meth:`TrackGraph.build_tracks` joins them with union-find into multi-view tracks; a connected
component holding two different keypoints of one image is *inconsistent*: it is either split (greedy union
by decreasing match confidence that never joins two keypoints of the same image, the default) or dropped.

Incremental use (the mapper adds one view at a time)::

    graph.add_matches("prompt.png", "003.png", m.kpts0, m.kpts1, m.confidence)
    cands = graph.candidates_2d3d("003.png", reconstruction_lookup(rec))   # 2D in 003 <-> point3D ids
    xy = graph.keypoints("003.png")[cands.kp_ids]

Keypoint ids are meant to be the ``point2D_idx`` of the image in the ``pycolmap.Reconstruction``
(``keypoints(image)`` row k = point2D k); the store only appends, so existing indices never move.

Coordinates: COLMAP pixels (top-left corner (0, 0), first pixel centre (0.5, 0.5)).  A keypoint's position
is the mean of the keypoints that fell into its cell (``position="mean"``, default) or the cell centre
(``"center"``); the mean may move by a fraction of a cell as matches arrive, the id never changes.

Persistence: :meth:`TrackGraph.save` / :meth:`TrackGraph.load` (one ``.npz``, written atomically), so a
resumed run restores the exact ids.
"""
from __future__ import annotations

import io
import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = [
    "KeypointStore",
    "TrackGraph",
    "TrackStats",
    "Candidates2D3D",
    "reconstruction_lookup",
]

_OFF = np.int64(1 << 30)
_EXACT_RES = 100.0  # cell_size == 0: keypoints merged when equal to 1/100 px
_VERSION = 1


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
        self._tree = None  # snap: KD-tree over the anchors, rebuilt after new ids

    def __len__(self) -> int:
        return len(self._anchor)

    # ---------------------------------------------------------------- grid / exact
    def _cell_keys(self, kpts: np.ndarray) -> np.ndarray:
        if self.quantise == "exact":
            c = np.round(kpts * _EXACT_RES)
        else:
            c = np.floor(kpts / self.cell_size)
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

    def lookup(self, kpts: np.ndarray) -> np.ndarray:
        """Ids the (N, 2) keypoints would get, -1 where they would create a new id (nothing is added)."""
        kpts = np.asarray(kpts, dtype=np.float64).reshape(-1, 2)
        if self.quantise != "snap":
            return np.array([self._index.get(int(k), -1) for k in self._cell_keys(kpts).tolist()], dtype=np.int64)
        if not len(self._anchor):
            return np.full(len(kpts), -1, np.int64)
        if self._tree is None:
            from scipy.spatial import cKDTree

            self._tree = cKDTree(self._anchor)
        d, j = self._tree.query(kpts, distance_upper_bound=0.5 * self.cell_size)
        return np.where(np.isfinite(d), j, -1).astype(np.int64)

    def keypoints(self) -> np.ndarray:
        """(N, 2) position of every id (row = id), COLMAP pixels."""
        if self.position == "mean" or self.quantise == "exact":
            return self._sum / np.maximum(self._count, 1)[:, None]
        if self.quantise == "snap":
            return self._anchor.copy()
        return (np.floor(self._anchor / self.cell_size) + 0.5) * self.cell_size

    def counts(self) -> np.ndarray:
        """(N,) how many incoming keypoints joined each id."""
        return self._count.copy()

    # persistence helpers
    def _arrays(self) -> dict[str, np.ndarray]:
        return {"anchor": self._anchor, "sum": self._sum, "count": self._count}

    @classmethod
    def _from_arrays(cls, cell_size: float, position: str, quantise: str, a: dict[str, np.ndarray]) -> "KeypointStore":
        s = cls(cell_size, position, quantise)
        s._anchor = np.asarray(a["anchor"], np.float64).reshape(-1, 2)
        s._sum = np.asarray(a["sum"], np.float64).reshape(-1, 2)
        s._count = np.asarray(a["count"], np.int64)
        if s.quantise != "snap" and len(s._anchor):
            s._index = {int(k): i for i, k in enumerate(s._cell_keys(s._anchor).tolist())}
        return s


@dataclass
class TrackStats:
    """Numbers of the last :meth:`TrackGraph.build_tracks` (lengths count images, i.e. representatives)."""

    num_tracks: int = 0
    num_observations: int = 0
    mean_length: float = 0.0
    max_length: int = 0
    inconsistent_components: int = 0  # components with keypoints of one image farther apart than alias_radius
    aliased_keypoints: int = 0  # keypoints merged into their image's representative (quantisation splits)
    dropped_keypoints: int = 0  # matched keypoints in no track (dropped, split off into short tracks)


@dataclass
class Candidates2D3D:
    """2D–3D candidates of one image: keypoint ``kp_ids[i]`` may see 3-D point ``point3D_ids[i]``.

    ``votes[i]`` counts the track members (other images' keypoints) that carry that 3-D point; a keypoint
    may appear several times with different points (PnP RANSAC sorts them out).
    """

    kp_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    point3D_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    votes: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    def __len__(self) -> int:
        return len(self.kp_ids)


PointLookup = Callable[[str, np.ndarray], np.ndarray]


def reconstruction_lookup(rec) -> PointLookup:
    """A :data:`PointLookup` over a ``pycolmap.Reconstruction``: ``(image name, kp ids) -> point3D ids``.

    Keypoint id k of an image is its ``point2D_idx`` k; -1 where the image is not registered, the index is
    past its points2D, or the 2-D point has no 3-D point.
    """
    by_name = {img.name: iid for iid, img in rec.images.items()}

    def lookup(name: str, kp_ids: np.ndarray) -> np.ndarray:
        out = np.full(len(kp_ids), -1, np.int64)
        iid = by_name.get(name)
        if iid is None:
            return out
        img = rec.image(iid)
        if not img.has_pose:
            return out
        pts = img.points2D
        n = len(pts)
        for j, k in enumerate(np.asarray(kp_ids).tolist()):
            if 0 <= k < n:
                p = pts[k]
                if p.has_point3D():
                    out[j] = int(p.point3D_id)
        return out

    return lookup


class TrackGraph:
    """Keypoint stores of every image + two-view correspondences + union-find tracks.

    Images are named by strings (the image file names).  Correspondences of one image pair are kept
    one-to-one: when several matches hit the same keypoint id, the most confident one wins.

    ``cell_size`` / ``quantise`` / ``position`` configure every image's :class:`KeypointStore`.

    ``alias_radius`` (px, default ``max(cell_size, 1)``): a connected component that holds several
    keypoints of one image all within this distance of the strongest one (most matched, by summed
    confidence) is *consistent*: those keypoints are the same surface point split over neighbouring cells
    (quantisation), so they become *aliases* of that image's *representative* keypoint.  A track lists one
    representative per image; aliases still belong to the track (``track_ids``, 2D–3D candidates).
    Components with keypoints of one image farther apart are inconsistent (see :meth:`build_tracks`).
    """

    def __init__(
        self,
        cell_size: float = 3.0,
        position: str = "mean",
        min_confidence: float = 0.0,
        alias_radius: float | None = None,
        quantise: str = "snap",
    ) -> None:
        self.cell_size = float(cell_size)
        self.quantise = quantise
        self.position = position
        self.min_confidence = float(min_confidence)
        self.alias_radius = float(max(self.cell_size, 1.0) if alias_radius is None else alias_radius)
        self._names: list[str] = []
        self._index: dict[str, int] = {}
        self._stores: list[KeypointStore] = []
        self._pairs: dict[tuple[int, int], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._dirty = True
        self._built_with: tuple[str, int] | None = None
        self._offsets = np.zeros(1, np.int64)
        self._node_track = np.zeros(0, np.int64)  # track of every node (-1: none); node = offset[image] + kp
        self._track_nodes = np.zeros(0, np.int64)  # members (aliases included) of all tracks, concatenated
        self._track_rep = np.zeros(0, bool)  # per member: is it its image's representative in the track
        self._track_ptr = np.zeros(1, np.int64)  # track k = _track_nodes[ptr[k]:ptr[k+1]]
        self.stats = TrackStats()

    # ------------------------------------------------------------------ images / keypoints
    @property
    def images(self) -> list[str]:
        return list(self._names)

    def _image(self, name: str, create: bool = True) -> int:
        i = self._index.get(name)
        if i is None:
            if not create:
                raise KeyError(f"TrackGraph: unknown image {name!r}")
            i = len(self._names)
            self._names.append(name)
            self._index[name] = i
            self._stores.append(KeypointStore(self.cell_size, self.position, self.quantise))
        return i

    def store(self, image: str) -> KeypointStore:
        return self._stores[self._image(image)]

    def add_keypoints(self, image: str, kpts: np.ndarray) -> np.ndarray:
        """Register keypoints of ``image`` (without matches); returns their ids."""
        self._dirty = True
        return self.store(image).add(kpts)

    def keypoints(self, image: str) -> np.ndarray:
        """(N, 2) positions of all keypoint ids of ``image`` (row = id); empty for an unknown image."""
        i = self._index.get(image)
        return self._stores[i].keypoints() if i is not None else np.zeros((0, 2))

    def num_keypoints(self, image: str) -> int:
        i = self._index.get(image)
        return len(self._stores[i]) if i is not None else 0

    # ------------------------------------------------------------------ matches
    def add_matches(
        self,
        image_a: str,
        image_b: str,
        kpts_a: np.ndarray,
        kpts_b: np.ndarray,
        confidence: np.ndarray | None = None,
    ) -> int:
        """Add correspondences ``kpts_a[i] <-> kpts_b[i]`` (pixels) between two images.

        Matches below ``min_confidence`` are ignored.  Returns the number of one-to-one keypoint-id
        correspondences now held for the pair (adding the same pair again merges).
        """
        if image_a == image_b:
            raise ValueError(f"add_matches: image_a and image_b are the same ({image_a!r})")
        ka = np.asarray(kpts_a, dtype=np.float64).reshape(-1, 2)
        kb = np.asarray(kpts_b, dtype=np.float64).reshape(-1, 2)
        if len(ka) != len(kb):
            raise ValueError(f"add_matches: {len(ka)} keypoints in {image_a!r} but {len(kb)} in {image_b!r}")
        conf = np.ones(len(ka)) if confidence is None else np.asarray(confidence, dtype=np.float64).reshape(-1)
        if len(conf) != len(ka):
            raise ValueError(f"add_matches: {len(conf)} confidences for {len(ka)} matches")
        keep = conf >= self.min_confidence
        ka, kb, conf = ka[keep], kb[keep], conf[keep]
        ia, ib = self._image(image_a), self._image(image_b)
        ida = self._stores[ia].add(ka)
        idb = self._stores[ib].add(kb)
        if ia > ib:
            ia, ib, ida, idb = ib, ia, idb, ida
        old = self._pairs.get((ia, ib))
        if old is not None:
            ida = np.concatenate([old[0], ida])
            idb = np.concatenate([old[1], idb])
            conf = np.concatenate([old[2], conf])
        self._pairs[(ia, ib)] = _one_to_one(ida, idb, conf)
        self._dirty = True
        return len(self._pairs[(ia, ib)][0])

    def pairs(self) -> list[tuple[str, str]]:
        return [(self._names[a], self._names[b]) for a, b in self._pairs]

    def pair_matches(self, image_a: str, image_b: str) -> tuple[np.ndarray, np.ndarray]:
        """``((M, 2) keypoint ids [id in a, id in b], (M,) confidence)`` of a pair (empty when unmatched)."""
        ia, ib = self._index.get(image_a), self._index.get(image_b)
        if ia is None or ib is None:
            return np.zeros((0, 2), np.int64), np.zeros(0)
        flip = ia > ib
        m = self._pairs.get((ib, ia) if flip else (ia, ib))
        if m is None:
            return np.zeros((0, 2), np.int64), np.zeros(0)
        ids = np.stack([m[1], m[0]] if flip else [m[0], m[1]], 1)
        return ids, m[2].copy()

    def correspondences(self, image: str) -> dict[int, list[tuple[str, int]]]:
        """Direct two-view matches of ``image``: ``{kp_id: [(other image, other kp_id), ...]}``."""
        i = self._index.get(image)
        out: dict[int, list[tuple[str, int]]] = {}
        if i is None:
            return out
        for (a, b), (ida, idb, _) in self._pairs.items():
            if a == i:
                mine, other, on = ida, idb, self._names[b]
            elif b == i:
                mine, other, on = idb, ida, self._names[a]
            else:
                continue
            for k, o in zip(mine.tolist(), other.tolist()):
                out.setdefault(k, []).append((on, o))
        return out

    # ------------------------------------------------------------------ tracks
    def _node_offsets(self) -> np.ndarray:
        return np.concatenate([[0], np.cumsum([len(st) for st in self._stores])]).astype(np.int64)

    def _img_of(self, nodes: np.ndarray) -> np.ndarray:
        return np.searchsorted(self._offsets, nodes, side="right") - 1

    def build_tracks(
        self, mode: str = "split", min_length: int = 2, include_aliases: bool = False
    ) -> list[list[tuple[str, int]]]:
        """Union-find tracks over all correspondences: ``[[(image, kp_id), ...], ...]``.

        Each track has one keypoint (the representative) per image, sorted by image (order of first
        appearance in the graph); ``include_aliases=True`` lists the aliases too.  Inconsistent components
        (keypoints of one image farther apart than ``alias_radius``): ``mode="split"`` rebuilds them by
        greedy union in decreasing match confidence that never joins two keypoints of one image;
        ``mode="drop"`` discards them.  Tracks seen in fewer than ``min_length`` images are left out.
        Results are cached until the next ``add_matches``.
        """
        self._build(mode, min_length)
        return [self._track_list(k, include_aliases) for k in range(len(self._track_ptr) - 1)]

    def track(self, k: int, include_aliases: bool = False) -> list[tuple[str, int]]:
        """Members of track ``k`` (index into the last :meth:`build_tracks`)."""
        return self._track_list(int(k), include_aliases)

    def _track_list(self, k: int, include_aliases: bool) -> list[tuple[str, int]]:
        a, b = int(self._track_ptr[k]), int(self._track_ptr[k + 1])
        nodes = self._track_nodes[a:b]
        if not include_aliases:
            nodes = nodes[self._track_rep[a:b]]
        img = self._img_of(nodes)
        kp = nodes - self._offsets[img]
        return [(self._names[i], int(q)) for i, q in zip(img.tolist(), kp.tolist())]

    def _build(self, mode: str = "split", min_length: int = 2) -> None:
        if mode not in ("split", "drop"):
            raise ValueError(f"build_tracks: mode must be 'split' or 'drop', got {mode!r}")
        if not self._dirty and self._built_with == (mode, min_length):
            return
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components

        off = self._node_offsets()
        self._offsets = off
        n = int(off[-1])
        n_img = max(len(self._names), 1)
        img_of = self._img_of(np.arange(n))
        if self._pairs:
            ea = np.concatenate([off[a] + m[0] for (a, b), m in self._pairs.items()])
            eb = np.concatenate([off[b] + m[1] for (a, b), m in self._pairs.items()])
            ec = np.concatenate([m[2] for m in self._pairs.values()])
        else:
            ea = eb = np.zeros(0, np.int64)
            ec = np.zeros(0)
        stats = TrackStats()
        lab = np.full(n, -1, np.int64)  # set label per node (before length filter)
        rep = np.zeros(n, bool)
        nodes = np.zeros(0, np.int64)
        if len(ea):
            _, label = connected_components(coo_matrix((np.ones(len(ea)), (ea, eb)), shape=(n, n)), directed=False)
            label = label.astype(np.int64)
            strength = np.bincount(ea, ec, minlength=n) + np.bincount(eb, ec, minlength=n)
            nodes = np.flatnonzero(np.bincount(ea, minlength=n) + np.bincount(eb, minlength=n))
            pos = np.concatenate([st.keypoints() for st in self._stores]) if n else np.zeros((0, 2))
            # per (component, image): representative = strongest node; the others must be aliases
            grp = label[nodes] * n_img + img_of[nodes]
            o = np.lexsort((nodes, -strength[nodes], grp))
            sn, sg = nodes[o], grp[o]
            head = np.ones(len(sn), bool)
            head[1:] = sg[1:] != sg[:-1]
            rep_of = sn[np.maximum.accumulate(np.where(head, np.arange(len(sn)), 0))]
            far = np.linalg.norm(pos[sn] - pos[rep_of], axis=1) > self.alias_radius
            bad_labels = np.unique(label[sn[far]])
            stats.inconsistent_components = int(len(bad_labels))
            bad = np.isin(label, bad_labels)
            good = ~bad[sn]
            lab[sn[good]] = label[sn[good]]
            rep[sn[good & head]] = True
            stats.aliased_keypoints = int(np.count_nonzero(good & ~head))
            if len(bad_labels) and mode == "split":
                sel = bad[ea]
                sub_nodes, sub_root = _greedy_consistent_labels(ea[sel], eb[sel], ec[sel], img_of)
                lab[sub_nodes] = n + sub_nodes[sub_root]  # cannot collide with component labels (< n)
                rep[sub_nodes] = True
        # length = number of images (= representatives); order tracks by first node, members by node id
        members = np.flatnonzero(lab >= 0)
        lengths = np.zeros(0, np.int64)
        track_nodes = np.zeros(0, np.int64)
        tid = np.zeros(0, np.int64)
        if len(members):
            uniq, inv = np.unique(lab[members], return_inverse=True)
            nrep = np.bincount(inv, weights=rep[members].astype(np.float64), minlength=len(uniq))
            keep = nrep[inv] >= min_length
            members, inv = members[keep], inv[keep]
            if len(members):
                first = np.full(len(uniq), np.iinfo(np.int64).max)
                np.minimum.at(first, inv, members)
                kept = np.unique(inv)
                rank = np.full(len(uniq), -1, np.int64)
                rank[kept[np.argsort(first[kept], kind="stable")]] = np.arange(len(kept))
                tid = rank[inv]
                o = np.lexsort((members, tid))
                track_nodes, tid = members[o], tid[o]
                lengths = np.bincount(tid, weights=rep[track_nodes].astype(np.float64), minlength=len(kept)).astype(np.int64)
        node_track = np.full(n, -1, np.int64)
        node_track[track_nodes] = tid
        stats.num_tracks = int(len(lengths))
        stats.num_observations = int(lengths.sum())
        stats.mean_length = float(lengths.mean()) if len(lengths) else 0.0
        stats.max_length = int(lengths.max()) if len(lengths) else 0
        stats.dropped_keypoints = int(len(nodes) - len(track_nodes))
        self.stats = stats
        self._node_track = node_track
        self._track_nodes = track_nodes
        self._track_rep = rep[track_nodes]
        self._track_ptr = np.concatenate([[0], np.cumsum(np.bincount(tid, minlength=len(lengths)))]).astype(np.int64)
        self._dirty = False
        self._built_with = (mode, min_length)

    def track_ids(self, image: str, mode: str = "split", min_length: int = 2) -> np.ndarray:
        """(N,) index into :meth:`build_tracks`'s list for every keypoint id of ``image`` (-1: no track);
        aliases get their track's index too."""
        self._build(mode, min_length)
        i = self._index.get(image)
        if i is None:
            return np.zeros(0, np.int64)
        return self._node_track[self._offsets[i]:self._offsets[i + 1]].copy()

    def representatives(self, image: str, mode: str = "split", min_length: int = 2) -> np.ndarray:
        """(N,) for every keypoint id of ``image``: the representative keypoint id of its track in this
        image (itself unless it is an alias; -1 when it has no track)."""
        self._build(mode, min_length)
        i = self._index.get(image)
        if i is None:
            return np.zeros(0, np.int64)
        a, b = int(self._offsets[i]), int(self._offsets[i + 1])
        out = np.full(b - a, -1, np.int64)
        in_img = (self._track_nodes >= a) & (self._track_nodes < b)
        nodes, reps = self._track_nodes[in_img], self._track_rep[in_img]
        t = self._node_track[nodes]
        rep_node = np.full(len(self._track_ptr), -1, np.int64)
        rep_node[t[reps]] = nodes[reps]
        out[nodes - a] = rep_node[t] - a
        return out

    def candidates_2d3d(
        self,
        image: str,
        lookup: PointLookup,
        via: str = "tracks",
        mode: str = "split",
    ) -> Candidates2D3D:
        """2D–3D candidates for registering ``image``.

        ``via="tracks"``: every member (aliases included) of the track of each keypoint of ``image`` in the
        other images is looked up with ``lookup(other image, kp ids) -> point3D ids (-1 none)`` (e.g.
        :func:`reconstruction_lookup`); the 2-D side is the track's representative keypoint in ``image``.
        ``via="direct"``: only the direct two-view matches of each keypoint.  Every distinct
        ``(kp_id, point3D_id)`` is returned once with its vote count, sorted by keypoint id then votes.
        """
        i = self._index.get(image)
        if i is None:
            return Candidates2D3D()
        others: dict[int, tuple[list[np.ndarray], list[np.ndarray]]] = {}
        if via == "tracks":
            self._build(mode, 2)
            off = self._offsets
            reps = self.representatives(image, mode)
            kp_sel = np.flatnonzero(reps >= 0)
            kp_sel = kp_sel[reps[kp_sel] == kp_sel]  # one entry per track: the representative
            t = self._node_track[off[i] + kp_sel]
            lens = self._track_ptr[t + 1] - self._track_ptr[t]
            rep_kp = np.repeat(kp_sel, lens)
            start = np.repeat(self._track_ptr[t], lens)
            within = np.arange(int(lens.sum())) - np.repeat(np.cumsum(lens) - lens, lens)
            nodes = self._track_nodes[start + within]
            j_of = self._img_of(nodes)
            for j in np.unique(j_of).tolist():
                if j == i:
                    continue
                sel = j_of == j
                others[int(j)] = ([rep_kp[sel]], [nodes[sel] - off[j]])
        elif via == "direct":
            for (a, b), (ida, idb, _) in self._pairs.items():
                if a == i:
                    lst = others.setdefault(b, ([], []))
                    lst[0].append(ida)
                    lst[1].append(idb)
                elif b == i:
                    lst = others.setdefault(a, ([], []))
                    lst[0].append(idb)
                    lst[1].append(ida)
        else:
            raise ValueError(f"candidates_2d3d: via must be 'tracks' or 'direct', got {via!r}")
        all_kp, all_pt = [], []
        for j, (mk, ok) in others.items():
            mk_a = np.concatenate(mk).astype(np.int64)
            ok_a = np.concatenate(ok).astype(np.int64)
            pts = np.asarray(lookup(self._names[j], ok_a), dtype=np.int64).reshape(-1)
            has = pts >= 0
            all_kp.append(mk_a[has])
            all_pt.append(pts[has])
        if not all_kp or not sum(len(a) for a in all_kp):
            return Candidates2D3D()
        kp = np.concatenate(all_kp)
        pt = np.concatenate(all_pt)
        pairs, votes = np.unique(np.stack([kp, pt], 1), axis=0, return_counts=True)
        order = np.lexsort((-votes, pairs[:, 0]))
        return Candidates2D3D(pairs[order, 0], pairs[order, 1], votes[order])

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | Path) -> None:
        """Write the whole graph (stores, matches, settings) to ``path`` (.npz), atomically."""
        from popesfm.sfm.state import atomic_write_bytes

        arrays: dict[str, np.ndarray] = {}
        meta = {"version": _VERSION, "cell_size": self.cell_size, "position": self.position,
                "quantise": self.quantise, "alias_radius": self.alias_radius,
                "min_confidence": self.min_confidence, "images": self._names}
        arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
        for i, s in enumerate(self._stores):
            for k, v in s._arrays().items():
                arrays[f"kp{i}_{k}"] = v
        keys = list(self._pairs)
        arrays["pairs"] = np.asarray(keys, np.int64).reshape(-1, 2)
        for j, key in enumerate(keys):
            ida, idb, conf = self._pairs[key]
            arrays[f"m{j}_ids"] = np.stack([ida, idb], 1)
            arrays[f"m{j}_conf"] = conf
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        atomic_write_bytes(Path(path), buf.getvalue())

    @classmethod
    def load(cls, path: str | Path) -> "TrackGraph":
        """Read a graph written by :meth:`save`."""
        with np.load(Path(path)) as z:
            meta = json.loads(bytes(z["meta"]).decode())
            if meta.get("version") != _VERSION:
                raise ValueError(f"{path}: track graph version {meta.get('version')} != {_VERSION}")
            g = cls(meta["cell_size"], meta["position"], meta["min_confidence"], meta["alias_radius"], meta["quantise"])
            for i, name in enumerate(meta["images"]):
                g._names.append(name)
                g._index[name] = i
                g._stores.append(KeypointStore._from_arrays(
                    g.cell_size, g.position, g.quantise, {k: z[f"kp{i}_{k}"] for k in ("anchor", "sum", "count")}))
            for j, (a, b) in enumerate(z["pairs"].tolist()):
                ids = z[f"m{j}_ids"]
                g._pairs[(int(a), int(b))] = (ids[:, 0].astype(np.int64), ids[:, 1].astype(np.int64),
                                              z[f"m{j}_conf"].astype(np.float64))
        return g


def _one_to_one(ida: np.ndarray, idb: np.ndarray, conf: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Keep each id at most once on each side, most confident first (greedy)."""
    if len(ida) == 0:
        return ida.astype(np.int64), idb.astype(np.int64), conf.astype(np.float64)
    order = np.lexsort((idb, ida, -conf))  # by confidence desc, deterministic ties
    ida, idb, conf = ida[order], idb[order], conf[order]
    _, first_a = np.unique(ida, return_index=True)
    keep = np.zeros(len(ida), bool)
    keep[first_a] = True
    ida, idb, conf = ida[keep], idb[keep], conf[keep]
    order = np.lexsort((idb, ida, -conf))
    ida, idb, conf = ida[order], idb[order], conf[order]
    _, first_b = np.unique(idb, return_index=True)
    keep = np.zeros(len(idb), bool)
    keep[first_b] = True
    ida, idb, conf = ida[keep], idb[keep], conf[keep]
    order = np.lexsort((idb, ida))
    return ida[order], idb[order], conf[order]


def _greedy_consistent_labels(
    ea: np.ndarray, eb: np.ndarray, ec: np.ndarray, img_of: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Union-find over edges in decreasing confidence (ties by node ids), refusing any union that would put
    two keypoints of one image in a set.  Image sets are Python-int bitmasks.

    Returns ``(nodes, roots)``: every node touched by an edge and the index (into ``nodes``) of its set's root.
    """
    nodes, local = np.unique(np.concatenate([ea, eb]), return_inverse=True)
    la, lb = local[: len(ea)].tolist(), local[len(ea):].tolist()
    parent = list(range(len(nodes)))
    mask = [1 << int(i) for i in img_of[nodes].tolist()]
    for k in np.lexsort((eb, ea, -ec)).tolist():
        a, b = la[k], lb[k]
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        while parent[b] != b:
            parent[b] = parent[parent[b]]
            b = parent[b]
        if a == b or mask[a] & mask[b]:
            continue  # same set, or it would join two keypoints of one image
        parent[b] = a
        mask[a] |= mask[b]
    roots = np.empty(len(nodes), np.int64)
    for x in range(len(nodes)):
        r = x
        while parent[r] != r:
            r = parent[r]
        roots[x] = r
    return nodes, roots
