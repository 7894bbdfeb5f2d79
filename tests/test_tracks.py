"""Keypoint quantisation (popesfm.sfm.tracks)."""

from __future__ import annotations

import numpy as np

from popesfm.sfm.tracks import KeypointStore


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
