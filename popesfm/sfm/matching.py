"""Which pairs of views are matched, and matching them on object crops (cached on disk).

Pairs: the prompt with every view, and each view with its ``k`` most similar views (cosine similarity of
global descriptors of the object crops), so the number of matched pairs grows linearly with the views —
never all pairs.  Matches are computed on the crops (object-centric: keypoints restricted to the object
masks) and mapped back to full-image pixel coordinates (COLMAP convention).
"""

from __future__ import annotations

import logging
from collections.abc import MutableMapping
from pathlib import Path
from typing import Any

import numpy as np

from ..types import Matches
from .views import View

log = logging.getLogger("popesfm.matching")


def select_pairs(
    num_views: int, descriptors: np.ndarray | None, k: int, prompt_index: int | None = None, sequential: int = 0
) -> list[tuple[int, int]]:
    """Pairs (i, j), i < j, over ``num_views`` items (the prompt included, at ``prompt_index``).

    The prompt is paired with every view; each view with its ``k`` nearest views by descriptor cosine
    similarity (or, without descriptors, its ``k`` neighbours in file order), plus its ``sequential``
    neighbours in file order on each side (photos of one object are usually taken walking around it).
    """
    pairs: set[tuple[int, int]] = set()
    views = [i for i in range(num_views) if i != prompt_index]
    if prompt_index is not None:
        for v in views:
            pairs.add((min(prompt_index, v), max(prompt_index, v)))
    if len(views) < 2 or k <= 0:
        return sorted(pairs)
    for a in range(len(views)):
        for d in range(1, sequential + 1):
            if a + d < len(views):
                pairs.add((views[a], views[a + d]))
    if descriptors is not None:
        D = np.asarray(descriptors, dtype=np.float64)[views]
        D = D / np.maximum(np.linalg.norm(D, axis=1, keepdims=True), 1e-12)
        S = D @ D.T
        np.fill_diagonal(S, -np.inf)
        for a, i in enumerate(views):
            for b in np.argsort(-S[a])[: min(k, len(views) - 1)]:
                j = views[int(b)]
                pairs.add((min(i, j), max(i, j)))
    else:
        half = max(1, (k + 1) // 2)
        for a, i in enumerate(views):
            for d in range(1, half + 1):
                for b in (a - d, a + d):
                    if 0 <= b < len(views):
                        j = views[b]
                        pairs.add((min(i, j), max(i, j)))
        # close the loop of an orbit: first and last views are often neighbours
        if len(views) > 3:
            pairs.add((min(views[0], views[-1]), max(views[0], views[-1])))
    return sorted(pairs)


def _cache_file(cache_dir: Path, a: View, b: View) -> Path:
    return cache_dir / "matches" / f"{a.name}__{b.name}.npz"


def cached_matches(cache_dir: Path, a: View, b: View) -> Matches | None:
    """The cached matches of the pair (``a``, ``b``), ``None`` when there are none; a damaged entry is deleted
    with a warning naming it, so the pair is matched again."""
    path = _cache_file(cache_dir, a, b)
    if not path.is_file():
        return None
    try:
        return _load_matches(path)
    except Exception as exc:
        log.warning("cache file %s is damaged (%s); matching the pair again", path, type(exc).__name__)
        path.unlink(missing_ok=True)
        return None


def match_views(
    matcher,
    a: View,
    b: View,
    crop_size: int,
    enlarge: float,
    object_centric: bool,
    cache_dir: Path | None = None,
    rotations: int = 1,
    rotation_gate: int = 100,
    rotation_gain: tuple[float, float] = (1.3, 10.0),
) -> Matches:
    """Match two views on their object crops (cached); returns full-image pixel coordinates.

    ``rotations`` > 1 adds an in-plane rotation search: views of an object from above, or of its top face
    from different sides, differ mostly by a turn of the image, which the learned descriptors do not
    tolerate beyond ~30 degrees.  Each angle (every 360 / rotations degrees, ``b``'s crop turned) is first
    scored cheaply (``matcher.rotation_scores``: mutual nearest descriptors + fundamental-matrix inliers):
    an upright score of at least ``rotation_gate`` ends the search; otherwise, if the best angle scores
    clearly above upright (``rotation_gain`` = (ratio, margin): >= ratio x upright and >= upright + margin),
    the pair is matched in full at that angle, and, when that match has fewer than ``rotation_gate``
    fundamental-matrix inliers or the upright score is at least half of ``rotation_gate``, upright too,
    keeping the one with more inliers.  So a pair costs one full
    match unless the scores are inconclusive (measured: 120 pairs of a 24-view scene took 127 full
    matches).  The sparse matchers keep each view's upright keypoints whatever the angle, so tracks chain
    across pairs exactly; ``Matches.rotation`` records the angle used.  Matchers without
    ``rotation_scores`` (SIFT is rotation invariant; the semi-dense ones) match upright only, and so does
    every pair without ``object_centric`` (``mapper.use_background``: whole images).
    """
    path = _cache_file(cache_dir, a, b) if cache_dir is not None else None
    if cache_dir is not None:
        hit = cached_matches(cache_dir, a, b)
        if hit is not None:
            return hit
    if object_centric:
        ca, cb = a.crop(crop_size, enlarge), b.crop(crop_size, enlarge)
        best = 0.0
        if rotations > 1 and hasattr(matcher, "rotation_scores"):
            try:
                up = matcher.rotation_scores(ca.image, cb.image, ca.mask, cb.mask, [0.0])[0.0]
                if up < rotation_gate:
                    angles = [k * 360.0 / rotations for k in range(1, rotations)]
                    scores = matcher.rotation_scores(ca.image, cb.image, ca.mask, cb.mask, angles)
                    cand = max(scores, key=lambda k: (scores[k], -k))
                    if scores[cand] >= max(rotation_gain[0] * up, up + rotation_gain[1]):
                        best = cand
            except RuntimeError as exc:  # e.g. out of GPU memory while scoring: this pair upright only
                import logging

                logging.getLogger(__name__).warning(
                    "rotation search skipped for %s - %s: %s",
                    a.name,
                    b.name,
                    str(exc).splitlines()[0] if str(exc) else type(exc).__name__,
                )
                best = 0.0
        if best:
            m = matcher.match(ca.image, cb.image, ca.mask, cb.mask, rotation=best)
            m = Matches(m.kpts0, m.kpts1, m.confidence, best)
            n = fundamental_inliers(m)
            if n < rotation_gate or up >= rotation_gate / 2:  # weak turned, or upright not hopeless
                mu = matcher.match(ca.image, cb.image, ca.mask, cb.mask)
                if fundamental_inliers(mu) >= n:
                    m = mu
        else:
            m = matcher.match(ca.image, cb.image, ca.mask, cb.mask)
        m = Matches(ca.to_full(m.kpts0), cb.to_full(m.kpts1), m.confidence, m.rotation)
    else:
        m = matcher.match(a.load(), b.load())
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez(tmp, kpts0=m.kpts0, kpts1=m.kpts1, confidence=m.confidence, rotation=m.rotation)
        tmp.replace(path)
    release_memory()
    return m


def fundamental_inliers(m: Matches, max_error: float = 4.0) -> int:
    """Inliers of a fundamental matrix fitted to ``m`` (``models.verify.fundamental_inliers``)."""
    from ..models.verify import fundamental_inliers as f_inliers

    return f_inliers(m.kpts0, m.kpts1, max_error)


def _load_matches(path: Path) -> Matches:
    """A pair's cache file (``kpts0``, ``kpts1``, ``confidence`` and, since the rotation search, ``rotation``)."""
    with np.load(path) as d:
        rot = float(d["rotation"]) if "rotation" in d.files else 0.0
        return Matches(d["kpts0"], d["kpts1"], d["confidence"], rot)


def release_memory() -> None:
    """Give freed heap memory back to the OS (glibc ``malloc_trim``; a no-op elsewhere).

    Each pair's images, crops and network activations are freed after matching, but glibc keeps the freed
    pages of differently sized allocations, so without this the resident size creeps up with the number of
    pairs (measured: +110 MB over 50 different pairs, flat with it; docs/benchmarks.md, "Memory and scale").
    """
    global _LIBC
    if _LIBC is None:
        try:
            import ctypes

            _LIBC = ctypes.CDLL("libc.so.6")
            _LIBC.malloc_trim.argtypes = [ctypes.c_size_t]
        except (OSError, AttributeError):
            _LIBC = False
    if _LIBC:
        _LIBC.malloc_trim(0)


_LIBC: Any = None  # ctypes.CDLL of libc once loaded, False where it cannot be


class MatchStore(MutableMapping):
    """``{(i, j): Matches}`` of the matched pairs, kept on disk: only the keys live in memory.

    ``names[i]`` is the name of view ``i``; a pair's matches are the cache file that :func:`match_views`
    writes (``cache_dir/matches/A__B.npz``) and are read back on each access, so memory does not grow with
    the number of pairs. A pair without its file (no cache, or the file went missing) is kept in memory.
    Iteration follows insertion order, like a dict (keypoint ids depend on it).
    """

    def __init__(self, cache_dir: Path, names: list[str]):
        self.dir = Path(cache_dir) / "matches"
        self.names = list(names)
        self._keys: dict[tuple[int, int], None] = {}
        self._mem: dict[tuple[int, int], Matches] = {}

    def _file(self, key: tuple[int, int]) -> Path:
        i, j = key
        return self.dir / f"{self.names[i]}__{self.names[j]}.npz"

    def __setitem__(self, key: tuple[int, int], m: Matches) -> None:
        key = (int(key[0]), int(key[1]))
        self._keys[key] = None
        self._mem.pop(key, None)
        if not _same_as_file(self._file(key), m):  # e.g. coordinates changed after matching: keep these
            self._mem[key] = m

    def __getitem__(self, key: tuple[int, int]) -> Matches:
        key = (int(key[0]), int(key[1]))
        if key not in self._keys:
            raise KeyError(key)
        if key in self._mem:
            return self._mem[key]
        return _load_matches(self._file(key))

    def __delitem__(self, key: tuple[int, int]) -> None:
        del self._keys[(int(key[0]), int(key[1]))]
        self._mem.pop((int(key[0]), int(key[1])), None)

    def __iter__(self):
        return iter(list(self._keys))

    def __len__(self) -> int:
        return len(self._keys)


def _same_as_file(f: Path, m: Matches) -> bool:
    """The cache file ``f`` holds exactly ``m`` (so ``m`` can be dropped and read back from it)."""
    try:
        with np.load(f) as d:
            return (
                np.array_equal(d["kpts0"], m.kpts0)
                and np.array_equal(d["kpts1"], m.kpts1)
                and np.array_equal(d["confidence"], m.confidence)
            )
    except Exception:  # missing or unreadable: keep the matches in memory instead
        return False
