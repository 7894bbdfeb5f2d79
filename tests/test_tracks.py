"""Keypoint quantisation and track building (popesfm.sfm.tracks)."""
from __future__ import annotations

import numpy as np
import pycolmap
import pytest

from popesfm.sfm.tracks import KeypointStore, TrackGraph, reconstruction_lookup


def test_snap_quantisation_merges_nearby_points_and_ids_are_stable():
    s = KeypointStore(cell_size=4.0)  # snap radius 2 px
    ids = s.add(np.array([[10.0, 10.0], [11.2, 11.1], [13.5, 10.0], [10.0, 10.0]]))
    assert ids.tolist() == [0, 0, 1, 0]  # within 2 px of the anchor -> same id, farther -> next id
    again = s.add(np.array([[14.0, 10.5], [9.0, 9.5], [100.0, 50.0], [101.0, 50.5]]))  # a later pair
    assert again.tolist() == [1, 0, 2, 2]
    assert len(s) == 3
    kp = s.keypoints()
    np.testing.assert_allclose(kp[0], np.mean([[10.0, 10.0], [11.2, 11.1], [10.0, 10.0], [9.0, 9.5]], axis=0))
    np.testing.assert_allclose(kp[2], [100.5, 50.25])
    assert s.lookup(np.array([[8.6, 9.0], [500.0, 500.0]])).tolist() == [0, -1]
    assert len(s) == 3  # lookup adds nothing
    # a point on a cell border: snap keeps one id, the fixed grid splits it
    border = np.array([[7.9, 20.0], [8.1, 20.0]])
    assert len(set(KeypointStore(cell_size=4.0).add(border).tolist())) == 1
    assert len(set(KeypointStore(cell_size=4.0, quantise="grid").add(border).tolist())) == 2


def test_grid_quantisation_like_hloc():
    s = KeypointStore(cell_size=4.0, quantise="grid")
    ids = s.add(np.array([[10.2, 10.3], [11.9, 11.5], [14.5, 10.0]]))
    assert ids.tolist() == [0, 0, 1]  # same 4-px cell [8, 12)^2 -> same id
    assert s.add(np.array([[8.0, 8.0], [15.9, 11.0]])).tolist() == [0, 1]
    c = KeypointStore(cell_size=4.0, position="center", quantise="grid")
    c.add(np.array([[10.2, 10.3]]))
    np.testing.assert_allclose(c.keypoints()[0], [10.0, 10.0])  # cell centre


def test_exact_mode_for_sparse_keypoints():
    s = KeypointStore(cell_size=0)
    ids = s.add(np.array([[10.25, 20.5], [10.25, 20.5], [10.75, 20.5]]))
    assert ids.tolist() == [0, 0, 1]  # only coincident keypoints merge


def _three_views(rng, n=300, noise=0.3):
    """The same n surface points seen in three images (image-to-image shifts), with per-pair keypoint noise."""
    base = rng.uniform(20, 600, (n, 2))
    # keep points well separated so that distinct points never share a track
    base = base[np.all(np.linalg.norm(base[:, None] - base[None], axis=2) + np.eye(len(base)) * 1e9 > 12, axis=1)]
    shift = {"a.png": np.zeros(2), "b.png": np.array([5.3, -2.1]), "c.png": np.array([11.7, 3.4])}
    obs = lambda name: base + shift[name] + rng.normal(scale=noise, size=base.shape)  # noqa: E731
    obs.shift = shift
    return base, obs


def test_tracks_span_three_views_with_pairwise_only_matches():
    rng = np.random.default_rng(0)
    base, obs = _three_views(rng)
    g = TrackGraph(cell_size=3.0)  # snap radius 1.5 px >> the 0.42 px jitter between two pairs' keypoints
    g.add_matches("a.png", "b.png", obs("a.png"), obs("b.png"), rng.uniform(0.5, 1, len(base)))
    g.add_matches("b.png", "c.png", obs("b.png"), obs("c.png"), rng.uniform(0.5, 1, len(base)))
    tracks = g.build_tracks()
    lengths = np.array([len(t) for t in tracks])
    # a and c were never matched directly: three-view tracks come only from the b-keypoint ids being shared
    assert (lengths == 3).sum() >= 0.98 * len(base)
    assert len(tracks) <= len(base) * 1.02
    assert g.stats.max_length == 3 and g.stats.inconsistent_components == 0
    # every track holds one keypoint per image, all of the same surface point
    for t in tracks:
        names = [name for name, _ in t]
        assert len(names) == len(set(names))
        which = {int(np.argmin(np.linalg.norm(base + obs.shift[name] - g.keypoints(name)[kp], axis=1))) for name, kp in t}
        assert len(which) == 1
    # per-keypoint track index, consistent with build_tracks
    tid = g.track_ids("c.png")
    for k, t in enumerate(tracks[:20]):
        for name, kp in t:
            assert g.track_ids(name)[kp] == k
    assert (tid >= 0).sum() >= 0.98 * len(base)


def test_inconsistent_component_is_split_or_dropped():
    def build(mode: str, b2=(300.0, 300.0)) -> tuple[TrackGraph, list]:
        g = TrackGraph(cell_size=2.0)
        g.add_matches("a", "b", [[10.0, 10.0]], [[100.0, 100.0]], [0.9])
        g.add_matches("a", "c", [[10.0, 10.0]], [[50.0, 50.0]], [0.8])
        g.add_matches("c", "b", [[50.0, 50.0]], [b2], [0.5])  # a wrong match: a second, far keypoint of b
        return g, g.build_tracks(mode=mode)

    g, tracks = build("split")
    assert g.stats.inconsistent_components == 1
    # greedy by confidence: a-b (0.9), a-c (0.8) joined, c-b2 refused
    assert tracks == [[("a", 0), ("b", 0), ("c", 0)]]
    g, tracks = build("drop")
    assert tracks == []
    # the second keypoint of b next to the first one is a quantisation split: an alias, not a conflict
    g, tracks = build("split", b2=(101.7, 100.6))
    assert g.stats.inconsistent_components == 0 and g.stats.aliased_keypoints == 1
    assert tracks == [[("a", 0), ("b", 0), ("c", 0)]]  # representative of b: the most confident keypoint
    assert g.build_tracks(include_aliases=True) == [[("a", 0), ("b", 0), ("b", 1), ("c", 0)]]
    assert g.representatives("b").tolist() == [0, 0]


def test_pair_matches_are_one_to_one_and_deduplicated():
    g = TrackGraph(cell_size=2.0)
    ka = np.array([[10.0, 10.0], [10.5, 10.5], [40.0, 40.0]])  # first two share a cell
    kb = np.array([[20.0, 20.0], [60.0, 60.0], [80.0, 80.0]])
    n = g.add_matches("a", "b", ka, kb, [0.4, 0.9, 0.7])
    assert n == 2
    ids, conf = g.pair_matches("a", "b")
    assert ids.tolist() == [[0, 1], [1, 2]] and conf.tolist() == [0.9, 0.7]
    assert g.add_matches("b", "a", kb, ka, [0.4, 0.9, 0.7]) == 2  # same pair again (swapped): merged
    ids_ba, _ = g.pair_matches("b", "a")
    assert ids_ba.tolist() == [[1, 0], [2, 1]]
    assert g.correspondences("a") == {0: [("b", 1)], 1: [("b", 2)]}
    with pytest.raises(ValueError):
        g.add_matches("a", "a", ka, ka)


def test_candidates_2d3d_through_tracks_and_a_reconstruction():
    rng = np.random.default_rng(1)
    base, obs = _three_views(rng, n=120)
    g = TrackGraph(cell_size=2.0)
    g.add_matches("a.png", "b.png", obs("a.png"), obs("b.png"))
    g.add_matches("b.png", "c.png", obs("b.png"), obs("c.png"))
    g.add_matches("a.png", "new.png", obs("a.png"), obs("c.png") + 1.0)
    # a reconstruction in which only c.png is registered, with 3-D points on its first 40 keypoints
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=640, height=480,
                                                    params=[500, 500, 320, 240], camera_id=1))
    kc = g.keypoints("c.png")
    rec.add_image_with_trivial_frame(pycolmap.Image(name="c.png", keypoints=kc, camera_id=1, image_id=1),
                                     pycolmap.Rigid3d())
    pid_of = {}
    for k in range(40):
        tr = pycolmap.Track()
        tr.add_element(1, k)
        pid_of[k] = rec.add_point3D(np.array([0.0, 0.0, 5.0 + k]), tr)
    lookup = reconstruction_lookup(rec)
    assert lookup("c.png", np.array([0, 39, 40, 10_000])).tolist() == [pid_of[0], pid_of[39], -1, -1]
    assert lookup("unknown.png", np.array([0])).tolist() == [-1]
    # new.png was matched to a.png only; its 3-D candidates come through a -> b -> c tracks
    direct = g.candidates_2d3d("new.png", lookup, via="direct")
    assert len(direct) == 0
    cands = g.candidates_2d3d("new.png", lookup)
    assert 35 <= len(cands) <= 40
    assert set(cands.point3D_ids.tolist()) <= set(pid_of.values())
    # the 2-D side is new.png's keypoint of the same surface point as c's keypoint
    kn = g.keypoints("new.png")
    pid_to_kc = {v: k for k, v in pid_of.items()}
    d = np.linalg.norm(kn[cands.kp_ids] - (kc[[pid_to_kc[p] for p in cands.point3D_ids]] + 1.0), axis=1)
    assert np.median(d) < 2.0


def test_persistence_round_trip(tmp_path):
    rng = np.random.default_rng(2)
    base, obs = _three_views(rng, n=150)
    g = TrackGraph(cell_size=3.0, min_confidence=0.1)
    g.add_matches("a.png", "b.png", obs("a.png"), obs("b.png"), rng.uniform(0, 1, len(base)))
    g.add_matches("b.png", "c.png", obs("b.png"), obs("c.png"), rng.uniform(0, 1, len(base)))
    path = tmp_path / "tracks.npz"
    g.save(path)
    h = TrackGraph.load(path)
    assert h.images == g.images and h.cell_size == 3.0 and h.min_confidence == 0.1
    for name in g.images:
        np.testing.assert_array_equal(h.keypoints(name), g.keypoints(name))
    assert h.pairs() == g.pairs()
    assert h.build_tracks() == g.build_tracks()
    # a resumed run continues with the same ids
    more = obs("c.png")
    assert np.array_equal(g.add_keypoints("c.png", more), h.add_keypoints("c.png", more))
    assert g.num_keypoints("c.png") == h.num_keypoints("c.png")
