"""Synthetic object scenes with exact ground truth.

A scene is one **target** object (a box whose six faces carry different photo-like textures: crops of
scikit-image's bundled sample photos blended with rich procedural texture) resting on a textured ground
plane, with a few **distractor** objects (boxes and triangular prisms with textures of the same kind but
from other photos) placed around it so that they partially occlude the target in some views.  Images are
rendered by exact, vectorised numpy ray casting, so every pose, mask and box written to ``gt.json`` is
exact for the rendered pixels.

Frames and conventions
----------------------
* The world frame is the **object frame**: origin at the centre of the target box, axes along its edges,
  ``+z`` up.  The ground plane is ``z = bbox_min[2]`` (the target rests on it).  Lengths are in object
  units (the target box is roughly one unit long, see ``gt["object"]``).
* Cameras use OpenCV axes (x right, y down, z forward).  A pose is ``cam_from_object`` (pycolmap's
  ``cam_from_world``): ``X_cam = R @ X_object + t``.
* Pixels and ``K`` use the COLMAP convention: the top-left pixel's centre is (0.5, 0.5).  The renderer
  casts the ray of pixel (row i, column j) through (j + 0.5, i + 0.5), so projecting a 3-D point with ``K``
  gives exactly its continuous position in the rendered image.
* Object ids in rendered id maps: ``ID_SKY = -1``, ``ID_GROUND = 0``, ``ID_TARGET = 1``, distractors
  ``2, 3, ...``.

Modules
-------
* :mod:`.scene` — :class:`SceneConfig`, the scene (:class:`Scene`, :func:`make_scene`) and its renderer;
* :mod:`.camera` — intrinsics and look-at / orbit poses;
* :mod:`.textures` — the photo-like face, ground and sky textures;
* :mod:`.files` — :func:`generate_scene` writes a scene folder (images, prompt, gt masks, ``gt.json``),
  :func:`load_gt` / :func:`load_mask` / :func:`cam_from_object` read it;
* :mod:`.bundle_problem` — :func:`make_synthetic_problem`, a bundle-adjustment problem with exact ground
  truth.
"""

from .bundle_problem import make_synthetic_problem
from .camera import intrinsics, look_at, orbit_camera, project
from .files import cam_from_object, generate_scene, load_gt, load_mask
from .scene import ID_TARGET, Scene, SceneConfig, make_scene

__all__ = [
    "ID_TARGET",
    "Scene",
    "SceneConfig",
    "cam_from_object",
    "generate_scene",
    "intrinsics",
    "load_gt",
    "load_mask",
    "look_at",
    "make_scene",
    "make_synthetic_problem",
    "orbit_camera",
    "project",
]
