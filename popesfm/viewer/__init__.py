"""Live browser viewer (viser) of a growing reconstruction, and ``popesfm view OUT``.

* :mod:`~popesfm.viewer.scene`: what is drawn (cameras, points, filters, mask overlay), pure functions;
* :mod:`~popesfm.viewer.live`: :class:`LiveViewer`, the viser server and the mapper's observer
  (``popesfm reconstruct --viewer``);
* :mod:`~popesfm.viewer.serve`: :func:`view_output`, an output folder served from disk (``popesfm view``);
* :mod:`~popesfm.viewer.access`: which browser pages may talk to the viewer, which files it opens.
"""

from __future__ import annotations

from .live import LiveViewer
from .scene import (
    CameraView,
    SceneSnapshot,
    ViewerConfig,
    camera_views_from_reconstruction,
    filter_points,
    overlay_mask,
    points_from_reconstruction,
    snapshot_from_reconstruction,
    world_from_cam,
    wxyz_from_matrix,
)
from .serve import view_output

__all__ = [
    "ViewerConfig",
    "CameraView",
    "SceneSnapshot",
    "LiveViewer",
    "view_output",
    "world_from_cam",
    "wxyz_from_matrix",
    "camera_views_from_reconstruction",
    "points_from_reconstruction",
    "snapshot_from_reconstruction",
    "filter_points",
    "overlay_mask",
]
