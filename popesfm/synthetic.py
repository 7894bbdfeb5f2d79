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

Files written by :func:`generate_scene` (and ``popesfm synth OUT``)::

    OUT/images/000.png ...      the views (RGB)
    OUT/prompt.png              tight crop of the target from an extra view that is not among the images
    OUT/gt_masks/000.png ...    visible (occlusion-aware) mask of the target, uint8 0/255
    OUT/gt_masks/prompt.png     the same for the prompt crop
    OUT/gt.json                 ground truth (schema below)

``gt.json``::

    {"units": "object units (box size given by object.bbox)",
     "convention": ...,
     "images": [{"name": "000.png", "width", "height", "K": 3x3,
                 "cam_from_object": {"R": 3x3, "t": [3]}, "camera_center": [3],
                 "mask": "gt_masks/000.png", "box": [x0, y0, x1, y1],   # visible mask extent (corners)
                 "visible_fraction", "full_box"}, ...],             # full_box: unoccluded silhouette
     "prompt": {same keys, with the crop's own K, plus "source_box": crop window in its full render,
                "source_width", "source_height", "source_K"},
     "object": {"kind": "box", "bbox_min": [3], "bbox_max": [3], "corners": 8x3, "diameter", "size"},
     "ground": {"z"}, "distractors": [{"id", "kind", "vertices"}], "config": {SceneConfig fields}}

``corners[k]`` has x from bbox_max when bit 0 of k is set, y when bit 1 is set, z when bit 2 is set.
"""
from __future__ import annotations

import json
import math
import re
from dataclasses import asdict, dataclass, fields
from functools import lru_cache
from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np

ID_SKY = -1
ID_GROUND = 0
ID_TARGET = 1

UNITS = "object units (box size given by object.bbox)"
CONVENTION = (
    "world frame = object frame (origin at the target box centre, z up, ground plane z = bbox_min[2]); "
    "cam_from_object: X_cam = R @ X_object + t, OpenCV camera axes (x right, y down, z forward); "
    "pixels and K in the COLMAP convention (top-left pixel centre = (0.5, 0.5)); boxes [x0, y0, x1, y1] "
    "are pixel-corner extents"
)

_MIP_LEVELS = 5  # object face textures: levels 0.._MIP_LEVELS (sizes are multiples of 2**_MIP_LEVELS)
_MIP_BIAS = 0.5  # sharper than the nominal trilinear level (less blur, still no visible aliasing)
_LIGHT = np.array([0.45, 0.3, 0.84]) / np.linalg.norm([0.45, 0.3, 0.84])

# Bundled scikit-image sample photos (shipped inside the wheel, no download needed).
_TARGET_PHOTOS = ("astronaut", "coffee", "chelsea", "rocket", "immunohistochemistry", "motorcycle")
_DISTRACTOR_PHOTOS = ("retina", "hubble_deep_field", "camera", "coins", "text", "page", "cell")
_GROUND_PHOTOS = ("gravel", "grass", "brick")


# ------------------------------------------------------------------------------------------------------
# Configuration
# ------------------------------------------------------------------------------------------------------
@dataclass
class SceneConfig:
    """Parameters of a synthetic scene.  Everything random is drawn from ``seed``.

    Angles in degrees, lengths in object units (the target box is about one unit long).
    """

    views: int = 12
    seed: int = 0
    width: int = 640
    height: int = 480
    focal_factor: float = 1.1  # fx = fy = focal_factor * width, principal point at the image centre
    n_distractors: int = 4
    elevation_deg: tuple[float, float] = (15.0, 60.0)  # camera elevation range above the ground plane
    radius: float = 4.0  # camera distance from the look-at point
    radius_jitter: float = 0.1  # relative: radius * U(1 - j, 1 + j)
    lookat_jitter: float = 0.1  # look-at point uniform in a ball of this radius around the target centre
    azimuth_jitter_deg: float = 8.0
    roll_jitter_deg: float = 3.0
    prompt_elevation_deg: float = 35.0
    prompt_radius: float | None = None  # None: 0.85 * radius
    prompt_margin: float = 0.06  # crop margin, fraction of the visible box's longer side (+2 px)
    min_visible_fraction: float = 0.35  # every image view shows at least this fraction of the target
    prompt_min_visible_fraction: float = 0.98
    distractor_distance: tuple[float, float] = (1.1, 2.0)  # distractor centre distance from the target
    target_size: tuple[float, float, float] | None = None  # None: drawn from the seed
    antialias: bool = True  # 2x2 supersampling of pixels at geometric edges (ids stay per pixel centre)
    texture_density: float = 320.0  # texels per object unit on object faces

    def __post_init__(self) -> None:
        self.elevation_deg = tuple(float(v) for v in self.elevation_deg)  # type: ignore[assignment]
        self.distractor_distance = tuple(float(v) for v in self.distractor_distance)  # type: ignore
        if self.target_size is not None:
            self.target_size = tuple(float(v) for v in self.target_size)  # type: ignore[assignment]
        if self.views < 1:
            raise ValueError("SceneConfig.views must be >= 1")
        if self.width < 16 or self.height < 16:
            raise ValueError("SceneConfig: width and height must be >= 16")
        if not 0 <= self.n_distractors <= 8:
            raise ValueError("SceneConfig.n_distractors must be in 0..8")
        lo, hi = self.elevation_deg
        if not (0.0 < lo <= hi < 90.0):
            raise ValueError("SceneConfig.elevation_deg must satisfy 0 < min <= max < 90")
        if self.radius <= 0 or not 0 <= self.radius_jitter < 0.5:
            raise ValueError("SceneConfig: radius must be > 0 and radius_jitter in [0, 0.5)")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "SceneConfig":
        """Rebuild a config from ``asdict(config)`` / ``gt["config"]`` (unknown keys are ignored)."""
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


# ------------------------------------------------------------------------------------------------------
# Camera helpers
# ------------------------------------------------------------------------------------------------------
def intrinsics(width: int, height: int, focal_factor: float = 1.1) -> np.ndarray:
    """Pinhole K (COLMAP pixel convention) with fx = fy = focal_factor * width, centred principal point."""
    f = focal_factor * width
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def look_at(center: Sequence[float], target: Sequence[float], roll_deg: float = 0.0
            ) -> tuple[np.ndarray, np.ndarray]:
    """Pose of a camera at ``center`` looking at ``target`` with the object-frame +z up in the image.

    Returns ``(R, t)`` of ``cam_from_object`` (``X_cam = R @ X + t``, OpenCV axes); ``roll_deg`` rotates
    the camera about its optical axis.
    """
    c = np.asarray(center, dtype=np.float64)
    f = np.asarray(target, dtype=np.float64) - c
    f /= np.linalg.norm(f)
    x = np.cross(f, [0.0, 0.0, 1.0])
    nx = np.linalg.norm(x)
    if nx < 1e-9:
        raise ValueError("look_at: viewing direction is parallel to the up axis")
    x /= nx
    y = np.cross(f, x)
    R = np.stack([x, y, f])
    if roll_deg:
        a = math.radians(roll_deg)
        Rz = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0, 0, 1.0]])
        R = Rz @ R
    return R, -R @ c


def orbit_camera(azimuth_deg: float, elevation_deg: float, radius: float,
                 lookat: Sequence[float] = (0.0, 0.0, 0.0), roll_deg: float = 0.0
                 ) -> tuple[np.ndarray, np.ndarray]:
    """``cam_from_object`` (R, t) of a camera on a sphere around ``lookat``, looking at it.

    Azimuth is measured in the object's x-y plane from +x towards +y, elevation above that plane.
    """
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    L = np.asarray(lookat, dtype=np.float64)
    C = L + radius * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    return look_at(C, L, roll_deg)


def project(K: np.ndarray, R: np.ndarray, t: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Project object-frame points X (N, 3) with ``cam_from_object`` (R, t): (N, 2) COLMAP pixels."""
    Xc = np.asarray(X, dtype=np.float64) @ np.asarray(R).T + np.asarray(t).reshape(1, 3)
    p = Xc @ np.asarray(K).T
    return p[:, :2] / p[:, 2:3]


# ------------------------------------------------------------------------------------------------------
# Textures
# ------------------------------------------------------------------------------------------------------
_PHOTO_FILES = {
    "astronaut": "astronaut.png", "coffee": "coffee.png", "chelsea": "chelsea.png", "rocket": "rocket.jpg",
    "immunohistochemistry": "ihc.png", "motorcycle": "motorcycle_left.png", "retina": "retina.jpg",
    "hubble_deep_field": "hubble_deep_field.jpg", "camera": "camera.png", "coins": "coins.png",
    "moon": "moon.png", "text": "text.png", "page": "page.png", "cell": "cell.png",
    "clock": "clock_motion.png", "gravel": "gravel.png", "grass": "grass.png", "brick": "brick.png",
}


@lru_cache(maxsize=None)
def _photo(name: str) -> np.ndarray:
    """A bundled scikit-image sample photo as float32 (H, W) or (H, W, 3) RGB in [0, 1].

    Read from the files shipped inside the scikit-image package (no download, and no import
    of ``skimage.io``, read with Pillow); falls back to the ``skimage.data`` loader if the file layout ever differs.
    """
    import skimage.data as skd

    path = Path(skd.__file__).parent / _PHOTO_FILES[name]
    if path.is_file():
        from PIL import Image

        with Image.open(path) as im:
            img = np.asarray(im.convert("RGB" if im.mode not in ("L", "I;16", "1") else "L"))
    elif name == "motorcycle":
        img = np.asarray(skd.stereo_motorcycle()[0])
    else:
        img = np.asarray(getattr(skd, name)())
    if img.ndim == 3 and img.shape[2] == 4:
        img = img[..., :3]
    img = img.astype(np.float32)
    img /= 255.0 if img.max() > 1.5 else 1.0
    return img


def _noise(rng: np.random.Generator, h: int, w: int, ch: int = 3, octaves: int = 6,
           base: int = 3, persistence: float = 0.6) -> np.ndarray:
    """Multi-octave value noise, zero mean / unit std per channel, float32 (h, w, ch)."""
    out = np.zeros((h, w, ch), np.float32)
    amp = 1.0
    for k in range(octaves):
        cells = base * 2**k
        gh, gw = max(2, int(round(cells * h / max(h, w)))), max(2, int(round(cells * w / max(h, w))))
        if gh > h // 2 or gw > w // 2:
            break
        g = rng.standard_normal((gh, gw, ch)).astype(np.float32)
        up = cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC)
        out += amp * up.reshape(h, w, ch)
        amp *= persistence
    out -= out.mean(axis=(0, 1), keepdims=True)
    out /= out.std(axis=(0, 1), keepdims=True) + 1e-6
    return out


def _draw_marks(rng: np.random.Generator, img: np.ndarray, n: int, margin: int = 0,
                saturation: float = 1.0) -> None:
    """Draw random antialiased circles, rectangles and polylines (corner-rich structure) in place."""
    h, w = img.shape[:2]
    s = min(h, w)
    for _ in range(n):
        c = rng.uniform(0.0, 1.0, 3)
        col = tuple(float(v) for v in c.mean() + saturation * (c - c.mean()))
        kind = rng.integers(0, 4)
        lo_x, hi_x = margin, max(margin + 1, w - margin)
        lo_y, hi_y = margin, max(margin + 1, h - margin)
        p = (int(rng.integers(lo_x, hi_x)), int(rng.integers(lo_y, hi_y)))
        size = int(rng.uniform(0.02, 0.12) * s) + 2
        size = min(size, max(2, margin)) if margin else size
        thick = int(rng.choice([-1, 1, 2, 3]))
        if kind == 0:
            cv2.circle(img, p, size, col, thick, cv2.LINE_AA)
        elif kind == 1:
            q = (p[0] + int(rng.integers(-size, size + 1)), p[1] + int(rng.integers(-size, size + 1)))
            cv2.rectangle(img, p, q, col, thick, cv2.LINE_AA)
        else:
            k = int(rng.integers(3, 6))
            pts = np.array(p) + rng.integers(-size, size + 1, size=(k, 2))
            pts = pts.astype(np.int32).reshape(-1, 1, 2)
            if kind == 2 or thick < 0:
                cv2.fillPoly(img, [pts], col, cv2.LINE_AA)
            else:
                cv2.polylines(img, [pts], bool(rng.integers(0, 2)), col, max(1, thick), cv2.LINE_AA)


def _procedural(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """Rich procedural colour texture: coloured multi-octave noise plus random marks, float32 [0, 1]."""
    n = _noise(rng, h, w, 3, octaves=7, base=2, persistence=float(rng.uniform(0.55, 0.75)))
    mix = rng.normal(0.0, 1.0, (3, 3)).astype(np.float32)
    mix /= np.linalg.norm(mix, axis=0, keepdims=True)
    base = rng.uniform(0.3, 0.7, 3).astype(np.float32)
    img = base + 0.16 * (n @ mix)
    img = np.clip(img, 0.0, 1.0).astype(np.float32)
    _draw_marks(rng, img, int(rng.integers(15, 35)), saturation=0.7)
    return img


def _colourise(rng: np.random.Generator, g: np.ndarray) -> np.ndarray:
    """Map a grey image to colour with a random dark->mid->bright quadratic colour ramp."""
    c0 = rng.uniform(0.0, 0.35, 3).astype(np.float32)
    c1 = rng.uniform(0.1, 0.9, 3).astype(np.float32)
    c2 = rng.uniform(0.65, 1.0, 3).astype(np.float32)
    g = g.astype(np.float32)[..., None]
    h = 1.0 - g
    return (c0 * (h * h) + c1 * (2.0 * g * h) + c2 * (g * g)).astype(np.float32)


def _photo_crop(rng: np.random.Generator, name: str, h: int, w: int, colourise: bool = True
                ) -> np.ndarray:
    """A random crop (random 90° rotation / flip) of a sample photo resized to (h, w, 3) float32
    (grey photos are colourised with a random ramp, or kept (h, w) grey when ``colourise`` is False)."""
    img = _photo(name)
    k = int(rng.integers(0, 4))
    if k:
        img = np.rot90(img, k)
    if rng.integers(0, 2):
        img = img[:, ::-1]
    H, W = img.shape[:2]
    aspect = w / h
    ch_max = min(H, W / aspect)
    ch = rng.uniform(0.75, 1.0) * ch_max
    cw = ch * aspect
    y0 = rng.uniform(0, H - ch)
    x0 = rng.uniform(0, W - cw)
    crop = np.ascontiguousarray(img[int(y0):int(y0 + ch), int(x0):int(x0 + cw)])
    crop = cv2.resize(crop, (w, h), interpolation=cv2.INTER_AREA)
    if crop.ndim == 2 and colourise:
        crop = _colourise(rng, crop)
    return crop.astype(np.float32)


def _face_texture(rng: np.random.Generator, photo: str, h: int, w: int) -> np.ndarray:
    """Photo crop blended with procedural texture: uint8 (h, w, 3)."""
    ph = _photo_crop(rng, photo, h, w)
    # equalise contrast across photos (similar texture statistics on target and distractors)
    mu = ph.mean(axis=(0, 1), keepdims=True)
    dev = ph - mu
    ph = mu + dev * (0.23 / (float(np.sqrt(np.mean(dev * dev))) + 1e-3))
    ph = np.clip(ph + 0.8 * (ph - cv2.GaussianBlur(ph, (0, 0), 1.5)), 0.0, 1.0)  # unsharp mask
    pr = _procedural(rng, h, w)
    a = float(rng.uniform(0.2, 0.35))
    tex = (1 - a) * ph + a * pr
    _draw_marks(rng, tex, int(rng.integers(1, 5)), saturation=0.8)
    return np.clip(tex * 255.0 + 0.5, 0, 255).astype(np.uint8)


def _periodic_noise(rng: np.random.Generator, n: int, ch: int, beta: float, fmin: float = 1.0
                    ) -> np.ndarray:
    """Periodic (tileable) 1/f^beta noise, (n, n, ch) float32, zero mean, unit std."""
    fy = np.fft.fftfreq(n)[:, None] * n
    fx = np.fft.rfftfreq(n)[None, :] * n
    f = np.sqrt(fx**2 + fy**2)
    amp = np.where(f >= fmin, 1.0 / np.maximum(f, 1e-9) ** beta, 0.0)
    out = np.empty((n, n, ch), np.float32)
    for c in range(ch):
        spec = (rng.standard_normal(amp.shape) + 1j * rng.standard_normal(amp.shape)) * amp
        x = np.fft.irfft2(spec, s=(n, n))
        out[..., c] = (x - x.mean()) / (x.std() + 1e-12)
    return out


def _ground_texture(rng: np.random.Generator, n: int = 1024) -> np.ndarray:
    """Tileable ground texture (n, n, 3) uint8: mirrored photo mosaic blended with periodic noise."""
    half = n // 2
    layers = []
    for name in _GROUND_PHOTOS:
        layers.append(_photo_crop(rng, name, half, half, colourise=False))
    wts = rng.dirichlet(np.ones(len(layers)))
    base = sum(float(wt) * layer for wt, layer in zip(wts, layers))
    base = (base - base.mean()) / (base.std() + 1e-6)
    tile = np.concatenate([np.concatenate([base, base[:, ::-1]], 1),
                           np.concatenate([base[::-1], base[::-1, ::-1]], 1)], 0)[..., None]
    small = _periodic_noise(rng, 256, 3, beta=1.0)
    pad = 8
    big = cv2.resize(np.pad(small, ((pad, pad), (pad, pad), (0, 0)), mode="wrap"),
                     ((256 + 2 * pad) * n // 256, (256 + 2 * pad) * n // 256),
                     interpolation=cv2.INTER_CUBIC)
    o = pad * n // 256
    big = big[o:o + n, o:o + n]
    # earthy base colour; photo detail as luminance, periodic noise as luminance + mild colour
    colour = rng.uniform([0.36, 0.31, 0.22], [0.55, 0.50, 0.42]).astype(np.float32)
    tint = rng.normal(0.0, 1.0, (3, 3)).astype(np.float32) * 0.025
    img = colour * (1.0 + 0.13 * tile + 0.12 * big[..., :1]) + big @ tint
    img = np.clip(img, 0, 1).astype(np.float32)
    _draw_marks(rng, img, 20, margin=40, saturation=0.35)
    return np.clip(img * 255 + 0.5, 0, 255).astype(np.uint8)


def _sky_texture(rng: np.random.Generator, w: int = 1024, h: int = 256) -> np.ndarray:
    """Equirectangular sky (rows: zenith -> horizon), periodic in azimuth, float32 (h, w, 3) in [0, 1]."""
    clouds = _periodic_noise(rng, w, 1, beta=1.6)[:h, :, 0]
    rows = np.linspace(0.0, 1.0, h, dtype=np.float32)[:, None, None]  # 0 zenith, 1 horizon
    zen = np.array([0.30, 0.45, 0.78], np.float32)
    hor = np.array([0.78, 0.84, 0.90], np.float32)
    sky = zen * (1 - rows) + hor * rows
    sky = sky + 0.07 * np.clip(clouds, -2, 2)[..., None]
    return np.clip(sky, 0, 1).astype(np.float32)


def _pyramid(img: np.ndarray, levels: int) -> list[np.ndarray]:
    out = [img]
    for _ in range(levels):
        prev = out[-1]
        if prev.shape[0] < 2 or prev.shape[1] < 2:
            break
        out.append(cv2.resize(prev, (prev.shape[1] // 2, prev.shape[0] // 2),
                              interpolation=cv2.INTER_AREA))
    return out


def _remap(img: np.ndarray, x: np.ndarray, y: np.ndarray, border: int) -> np.ndarray:
    """Bilinear lookup of ``img`` at OpenCV coordinates (texel centres at integers): (n, 3) float32."""
    n = x.shape[0]
    cols = 1024
    rows = max(1, -(-n // cols))
    mx = np.zeros(rows * cols, np.float32)
    my = np.zeros(rows * cols, np.float32)
    mx[:n] = x
    my[:n] = y
    out = cv2.remap(img, mx.reshape(rows, cols), my.reshape(rows, cols), cv2.INTER_LINEAR,
                    borderMode=border)
    return out.reshape(rows * cols, -1)[:n].astype(np.float32)


# ------------------------------------------------------------------------------------------------------
# Geometry
# ------------------------------------------------------------------------------------------------------
class Solid:
    """A convex polyhedron with one texture frame per face.

    ``vertices`` (V, 3) in the object frame; ``faces`` lists vertex indices per face.  Faces are stored as
    outward half-spaces ``normals @ x <= offsets``.
    """

    def __init__(self, kind: str, vertices: np.ndarray, faces: list[list[int]]):
        self.kind = kind
        self.vertices = np.asarray(vertices, dtype=np.float64)
        self.faces = [list(f) for f in faces]
        c = self.vertices.mean(axis=0)
        normals, offsets = [], []
        for f in self.faces:
            p = self.vertices[f]
            n = np.cross(p[1] - p[0], p[2] - p[0])
            n /= np.linalg.norm(n)
            if n @ (p[0] - c) < 0:
                n = -n
            normals.append(n)
            offsets.append(float(n @ p[0]))
        self.normals = np.array(normals)
        self.offsets = np.array(offsets)
        self.center = c
        self.footprint_radius = float(np.max(np.linalg.norm(self.vertices[:, :2] - c[:2], axis=1)))

    def face_frame(self, k: int, density: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, int]:
        """Texture frame of face k: origin O, scaled axes U, V (texel coords = (X - O) @ U, (X - O) @ V)
        and texture size (w, h) in texels (multiples of 2**_MIP_LEVELS)."""
        n = self.normals[k]
        p = self.vertices[self.faces[k]]
        down = np.array([0.0, 0.0, -1.0])
        v = down - n * (n @ down)
        if np.linalg.norm(v) < 0.3:
            ref = np.array([-1.0, 0.0, 0.0])
            v = ref - n * (n @ ref)
        v /= np.linalg.norm(v)
        u = np.cross(n, v)
        a = (p - p[0]) @ u
        b = (p - p[0]) @ v
        wu, hv = a.max() - a.min(), b.max() - b.min()
        q = 2**_MIP_LEVELS
        tw = max(q, int(math.ceil(density * wu / q)) * q)
        th = max(q, int(math.ceil(density * hv / q)) * q)
        O = p[0] + a.min() * u + b.min() * v
        return O, u * (tw / wu), v * (th / hv), tw, th


def _box(size: Sequence[float], center: Sequence[float] = (0, 0, 0), yaw: float = 0.0) -> Solid:
    sx, sy, sz = (float(s) / 2 for s in size)
    V = np.array([[x, y, z] for z in (-sz, sz) for y in (-sy, sy) for x in (-sx, sx)])
    F = [[0, 2, 6, 4], [1, 3, 7, 5], [0, 1, 5, 4], [2, 3, 7, 6], [0, 1, 3, 2], [4, 5, 7, 6]]
    return Solid("box", _place(V, center, yaw), F)


def _place(V: np.ndarray, center: Sequence[float], yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return V @ Rz.T + np.asarray(center, dtype=np.float64)


def _random_distractor(rng: np.random.Generator) -> tuple[str, np.ndarray, list[list[int]]]:
    """Vertices (centred in x-y, bottom at z = 0) and faces of a random box or triangular prism."""
    kind = str(rng.choice(["box", "box", "prism_lying", "prism_standing"]))
    if kind == "box":
        sx, sy, sz = rng.uniform(0.4, 0.9), rng.uniform(0.4, 0.9), rng.uniform(0.5, 1.0)
        V = np.array([[x, y, z] for z in (0, sz) for y in (-sy / 2, sy / 2) for x in (-sx / 2, sx / 2)])
        F = [[0, 2, 6, 4], [1, 3, 7, 5], [0, 1, 5, 4], [2, 3, 7, 6], [0, 1, 3, 2], [4, 5, 7, 6]]
    elif kind == "prism_lying":
        w, length, h = rng.uniform(0.5, 0.9), rng.uniform(0.5, 0.9), rng.uniform(0.5, 0.95)
        a = rng.uniform(-0.3, 0.3) * w
        tri = [(-w / 2, 0.0), (w / 2, 0.0), (a, h)]
        V = np.array([[x, y, z] for y in (-length / 2, length / 2) for (x, z) in tri])
        F = [[0, 1, 2], [3, 4, 5], [0, 1, 4, 3], [1, 2, 5, 4], [2, 0, 3, 5]]
    else:
        r = rng.uniform(0.3, 0.5)
        ang = rng.uniform(0, 2 * np.pi) + np.array([0.0, 2.1, 4.2]) + rng.uniform(-0.3, 0.3, 3)
        h = rng.uniform(0.5, 1.0)
        tri = np.stack([r * np.cos(ang), r * np.sin(ang)], 1)
        tri -= tri.mean(axis=0)
        V = np.array([[x, y, z] for z in (0.0, h) for (x, y) in tri])
        F = [[0, 1, 2], [3, 4, 5], [0, 1, 4, 3], [1, 2, 5, 4], [2, 0, 3, 5]]
    return kind, V, F


# ------------------------------------------------------------------------------------------------------
# Scene and renderer
# ------------------------------------------------------------------------------------------------------
class Scene:
    """Target box + distractors + ground + sky, with a vectorised ray-casting renderer.

    Build with :func:`make_scene`.  ``solids[0]`` is the target (id ``ID_TARGET``), ``solids[k]`` has id
    ``k + 1``.
    """

    def __init__(self, config: SceneConfig):
        self.config = config
        ss = np.random.SeedSequence([int(config.seed), 0x5EED])
        rng_geo, rng_tex = (np.random.default_rng(s) for s in ss.spawn(2))
        # target
        if config.target_size is not None:
            size = np.asarray(config.target_size, dtype=np.float64)
        else:
            size = np.array([rng_geo.uniform(0.8, 1.1), rng_geo.uniform(0.55, 0.85),
                             rng_geo.uniform(0.5, 0.8)])
        self.target_size = size
        self.bbox_min = -size / 2
        self.bbox_max = size / 2
        self.ground_z = float(self.bbox_min[2])
        self.solids: list[Solid] = [_box(size)]
        # distractors around the target, stratified in azimuth
        n = config.n_distractors
        phase = rng_geo.uniform(0, 2 * np.pi)
        r_target = float(np.hypot(size[0], size[1]) / 2)
        dlo, dhi = config.distractor_distance
        for k in range(n):
            for _attempt in range(200):
                kind, V, F = _random_distractor(rng_geo)
                az = phase + 2 * np.pi * k / n + rng_geo.uniform(-0.35, 0.35)
                dist = rng_geo.uniform(dlo, dhi)
                yaw = rng_geo.uniform(0, 2 * np.pi)
                ctr = (dist * math.cos(az), dist * math.sin(az), self.ground_z)
                s = Solid(kind, _place(V, ctr, yaw), F)
                ok = dist >= r_target + s.footprint_radius + 0.12 and all(
                    np.linalg.norm(s.center[:2] - o.center[:2]) >= s.footprint_radius
                    + o.footprint_radius + 0.1 for o in self.solids[1:])
                if ok:
                    self.solids.append(s)
                    break
            else:  # pragma: no cover - only with extreme configs
                raise RuntimeError("could not place the distractor objects without overlap; "
                                   "widen distractor_distance or use fewer distractors")
        self._build_textures(rng_tex)

    # -------------------------------------------------------------------------------------- textures
    def _build_textures(self, rng: np.random.Generator) -> None:
        cfg = self.config
        target_photos = list(rng.permutation(_TARGET_PHOTOS))
        faces = []  # (solid index, face index, O, U, V, tw, th, texture uint8)
        for si, s in enumerate(self.solids):
            for fk in range(len(s.faces)):
                O, U, V, tw, th = s.face_frame(fk, cfg.texture_density)
                photo = (target_photos[fk % len(target_photos)] if si == 0
                         else str(rng.choice(_DISTRACTOR_PHOTOS)))
                faces.append((si, fk, O, U, V, tw, th, _face_texture(rng, photo, th, tw)))
        # shelf-pack the face textures into one atlas (offsets multiples of 2**_MIP_LEVELS)
        q = 2**_MIP_LEVELS
        atlas_w = 4096
        order = sorted(range(len(faces)), key=lambda i: -faces[i][6])
        offs = [None] * len(faces)
        x = y = shelf_h = 0
        for i in order:
            tw, th = faces[i][5], faces[i][6]
            if x + tw > atlas_w:
                x, y, shelf_h = 0, y + shelf_h, 0
            offs[i] = (x, y)
            x += tw
            shelf_h = max(shelf_h, th)
        atlas_h = -(-(y + shelf_h) // q) * q
        atlas = np.zeros((atlas_h, atlas_w, 3), np.uint8)
        for i, f in enumerate(faces):
            ox, oy = offs[i]
            atlas[oy:oy + f[6], ox:ox + f[5]] = f[7]
        self.atlas = _pyramid(atlas, _MIP_LEVELS)
        # per-face table
        self.face_base = np.cumsum([0] + [len(s.faces) for s in self.solids])[:-1]
        nf = len(faces)
        tab = np.zeros((nf, 16))
        for i, (si, fk, O, U, V, tw, th, _) in enumerate(faces):
            n = self.solids[si].normals[fk]
            shade = 0.42 + 0.58 * max(0.0, float(n @ _LIGHT))
            rho = math.sqrt(np.linalg.norm(U) * np.linalg.norm(V))
            tab[i] = [*O, *U, *V, offs[i][0], offs[i][1], tw, th, shade, rho, 0.0]
        self._faces = tab
        self._normals = np.concatenate([s.normals for s in self.solids], 0)
        self.face_textures = [f[7] for f in faces]
        # ground and sky
        self.ground_size = 1024
        self.ground_period = 4.0  # object units per ground tile
        self.ground = _pyramid(_ground_texture(rng, self.ground_size), 8)
        self.sky = _sky_texture(rng)

    # ---------------------------------------------------------------------------------------- tracing
    @staticmethod
    def _rays(K: np.ndarray, R: np.ndarray, width: int, height: int) -> np.ndarray:
        """World ray directions through the pixel centres (j + 0.5, i + 0.5), camera-z component 1."""
        M = R.T @ np.linalg.inv(K)
        u = np.arange(width, dtype=np.float64) + 0.5
        v = np.arange(height, dtype=np.float64) + 0.5
        return u[None, :, None] * M[:, 0] + (v[:, None, None] * M[:, 1] + M[:, 2])

    @staticmethod
    def _intersect(s: Solid, C: np.ndarray, D: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ray / convex solid (Cyrus-Beck slabs): (hit bool, entry parameter, entry face) per ray.

        Rays ``C + s * D`` (D: (n, 3)); the camera is outside every solid."""
        den = D @ s.normals.T
        num = s.offsets - s.normals @ C
        with np.errstate(divide="ignore", invalid="ignore"):
            sv = num / den
        s_in = np.where(den < 0, sv, -np.inf)
        fk = np.argmax(s_in, axis=1)
        s_enter = np.take_along_axis(s_in, fk[:, None], 1)[:, 0]
        s_exit = np.where(den > 0, sv, np.inf).min(axis=1)
        hit = (s_enter <= s_exit) & (s_enter > 0)
        if np.any(num < 0):  # a ray parallel to a face plane it is outside of never enters
            hit &= ~((den == 0) & (num < 0)).any(axis=1)
        return hit, s_enter, fk

    def _trace(self, K: np.ndarray, R: np.ndarray, t: np.ndarray, width: int, height: int,
               objects: Sequence[int] | None, ground: bool = True):
        """Nearest hit at every pixel centre: (D rays (h, w, 3), C, depth, object id, face index).

        Each solid is only intersected with the rays of the bounding rectangle of its projected
        vertices (exact culling: a convex solid projects inside the hull of its vertices)."""
        K = np.asarray(K, dtype=np.float64)
        R = np.asarray(R, dtype=np.float64)
        t = np.asarray(t, dtype=np.float64).reshape(3)
        C = -R.T @ t
        D = self._rays(K, R, width, height)  # world directions with camera-z component 1
        depth = np.full((height, width), np.inf)
        oid = np.full((height, width), ID_SKY, np.int16)
        fid = np.zeros((height, width), np.int16)
        if ground and C[2] > self.ground_z:
            dz = D[..., 2]
            hit = dz < 0
            depth[hit] = (self.ground_z - C[2]) / dz[hit]
            oid[hit] = ID_GROUND
        for si in (range(len(self.solids)) if objects is None else objects):
            s = self.solids[si]
            Xc = s.vertices @ R.T + t
            if np.all(Xc[:, 2] > 1e-6):
                p = Xc @ K.T
                px, py = p[:, 0] / p[:, 2], p[:, 1] / p[:, 2]
                x0 = max(0, int(math.floor(px.min() - 0.5)) - 1)
                x1 = min(width, int(math.ceil(px.max() - 0.5)) + 2)
                y0 = max(0, int(math.floor(py.min() - 0.5)) - 1)
                y1 = min(height, int(math.ceil(py.max() - 0.5)) + 2)
            elif np.all(Xc[:, 2] <= 0):
                continue
            else:
                x0, x1, y0, y1 = 0, width, 0, height
            if x1 <= x0 or y1 <= y0:
                continue
            hit, s_enter, fk = self._intersect(s, C, D[y0:y1, x0:x1].reshape(-1, 3))
            shape = (y1 - y0, x1 - x0)
            sub_d = depth[y0:y1, x0:x1]
            better = (hit & (s_enter < sub_d.reshape(-1))).reshape(shape)
            if not better.any():
                continue
            sub_d[better] = s_enter.reshape(shape)[better]
            oid[y0:y1, x0:x1][better] = si + 1
            fid[y0:y1, x0:x1][better] = fk.reshape(shape)[better]
        return D, C, depth, oid, fid

    def _trace_list(self, C: np.ndarray, D: np.ndarray, objects: Sequence[int] | None, ground: bool):
        """Nearest hit of arbitrary rays ``C + s * D`` (D: (n, 3)): (depth, object id, face index)."""
        n = D.shape[0]
        depth = np.full(n, np.inf)
        oid = np.full(n, ID_SKY, np.int16)
        fid = np.zeros(n, np.int16)
        if ground and C[2] > self.ground_z:
            hit = D[:, 2] < 0
            depth[hit] = (self.ground_z - C[2]) / D[hit, 2]
            oid[hit] = ID_GROUND
        for si in (range(len(self.solids)) if objects is None else objects):
            hit, s_enter, fk = self._intersect(self.solids[si], C, D)
            better = hit & (s_enter < depth)
            depth[better] = s_enter[better]
            oid[better] = si + 1
            fid[better] = fk[better]
        return depth, oid, fid

    # ---------------------------------------------------------------------------------------- shading
    def _shade(self, D: np.ndarray, C: np.ndarray, depth: np.ndarray, oid: np.ndarray,
               fid: np.ndarray, focal: float) -> np.ndarray:
        """Colours (n, 3) float32 in [0, 255] of rays D (n, 3) with their hits (depth, oid, fid).

        ``focal`` (pixels) sets the mip level from each sample's footprint."""
        out = np.empty((D.shape[0], 3), np.float32)
        # objects: trilinear (mip-mapped) lookup in the face atlas, Lambertian shade per face
        idx = np.flatnonzero(oid > 0)
        if idx.size:
            d = D[idx]
            s = depth[idx]
            g = self.face_base[oid[idx] - 1] + fid[idx]
            tab = self._faces[g]
            rel = C + s[:, None] * d - tab[:, 0:3]
            tu = np.einsum("ij,ij->i", rel, tab[:, 3:6])
            tv = np.einsum("ij,ij->i", rel, tab[:, 6:9])
            cos = np.abs(np.einsum("ij,ij->i", self._normals[g], d)) / np.linalg.norm(d, axis=1)
            lam = np.log2(np.maximum(tab[:, 14] * s / (focal * np.sqrt(np.maximum(cos, 0.05))), 1e-9)) - _MIP_BIAS
            col = self._trilinear(self.atlas, lam, tu, tv, tab[:, 9:13], cv2.BORDER_REPLICATE)
            out[idx] = col * tab[:, 13:14].astype(np.float32)
        # ground: tiled texture (wrap), trilinear
        idx = np.flatnonzero(oid == ID_GROUND)
        if idx.size:
            d = D[idx]
            s = depth[idx]
            rho = self.ground_size / self.ground_period
            tu = np.mod((C[0] + s * d[:, 0]) * rho, self.ground_size)
            tv = np.mod((C[1] + s * d[:, 1]) * rho, self.ground_size)
            cos = np.abs(d[:, 2]) / np.linalg.norm(d, axis=1)
            lam = np.log2(np.maximum(rho * s / (focal * np.sqrt(np.maximum(cos, 0.05))), 1e-9)) - _MIP_BIAS
            col = self._trilinear(self.ground, lam, tu, tv, None, cv2.BORDER_WRAP)
            out[idx] = col * np.float32(0.42 + 0.58 * _LIGHT[2])
        # sky: direction lookup (points at infinity)
        idx = np.flatnonzero(oid == ID_SKY)
        if idx.size:
            d = D[idx]
            az = np.arctan2(d[:, 1], d[:, 0])
            el = np.arctan2(d[:, 2], np.hypot(d[:, 0], d[:, 1]))
            sh, sw = self.sky.shape[:2]
            x = (az / (2 * np.pi) % 1.0) * sw - 0.5
            y = (1.0 - np.clip(el, 0, np.pi / 2) / (np.pi / 2)) * (sh - 1)
            out[idx] = _remap(self.sky, x, y, cv2.BORDER_WRAP) * 255.0
        return out

    @staticmethod
    def _trilinear(levels: list[np.ndarray], lam: np.ndarray, tu: np.ndarray, tv: np.ndarray,
                   rect: np.ndarray | None, border: int) -> np.ndarray:
        """Mip-mapped bilinear lookup.  (tu, tv): corner-based texel coords at level 0, inside the face
        rectangle ``rect`` (offset x, offset y, width, height in the atlas) or tiled (rect None)."""
        top = len(levels) - 1
        lam = np.clip(lam, 0.0, top).astype(np.float32)
        l0 = np.minimum(lam.astype(np.int8), top - 1) if top > 0 else np.zeros(lam.shape, np.int8)
        fr = lam - l0  # in [0, 1]; weight of level l0 + 1
        out = np.empty((lam.shape[0], 3), np.float32)
        for lv in range(max(top, 1)):
            idx = np.flatnonzero(l0 == lv)
            if idx.size == 0:
                continue
            f = fr[idx][:, None]
            acc = None
            for lev, wgt in ((lv, 1.0 - f), (lv + 1, f)):
                if lev > top:
                    continue
                sc = 0.5**lev
                if rect is None:
                    size = levels[lev].shape[0]
                    x = np.mod(tu[idx] * sc - 0.5, size)
                    y = np.mod(tv[idx] * sc - 0.5, size)
                else:
                    r = rect[idx] * sc
                    x = np.clip(tu[idx] * sc, 0.5, r[:, 2] - 0.5) + (r[:, 0] - 0.5)
                    y = np.clip(tv[idx] * sc, 0.5, r[:, 3] - 0.5) + (r[:, 1] - 0.5)
                val = wgt * _remap(levels[lev], x, y, border)
                acc = val if acc is None else acc + val
            out[idx] = acc
        return out

    # ----------------------------------------------------------------------------------------- public
    def render(self, K: np.ndarray, R: np.ndarray, t: np.ndarray, width: int, height: int, *,
               antialias: bool | None = None, objects: Sequence[int] | None = None,
               ground: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Render a view of the scene.

        ``K`` (3x3, COLMAP pixel convention), ``(R, t)`` = ``cam_from_object`` (``X_cam = R @ X + t``,
        OpenCV axes).  ``objects``: indices into ``solids`` to include (default all; 0 = the target);
        ``ground=False`` drops the ground plane.  Returns ``(rgb uint8 (H, W, 3), ids int32 (H, W),
        depth float32 (H, W))``: ids and depth (camera z, ``inf`` for sky) are exact at each pixel centre.
        Colours are one mip-mapped (trilinear) sample per pixel centre; with ``antialias`` (default: the
        config's) the pixels next to a geometric edge (a change of face or object) are the mean of a
        2x2 grid of samples at (±0.25, ±0.25) px instead.
        """
        aa = self.config.antialias if antialias is None else antialias
        D, C, depth, oid, fid = self._trace(K, R, t, width, height, objects, ground)
        focal = float(math.sqrt(abs(K[0][0] * K[1][1])))
        key = np.where(oid > 0, self.face_base[np.maximum(oid, 1) - 1] + fid + 2, oid + 1)
        col = self._shade(D.reshape(-1, 3), C, depth.reshape(-1), oid.reshape(-1), fid.reshape(-1), focal)
        if aa:
            edge = np.zeros((height, width), np.uint8)
            dx = key[:, 1:] != key[:, :-1]
            dy = key[1:] != key[:-1]
            edge[:, 1:] |= dx
            edge[:, :-1] |= dx
            edge[1:] |= dy
            edge[:-1] |= dy
            idx = np.flatnonzero(edge.reshape(-1))
            if idx.size:
                M = np.asarray(R, dtype=np.float64).T @ np.linalg.inv(np.asarray(K, dtype=np.float64))
                base = D.reshape(-1, 3)[idx]
                acc = np.zeros((idx.size, 3), np.float32)
                for ox, oy in ((-0.25, -0.25), (0.25, -0.25), (-0.25, 0.25), (0.25, 0.25)):
                    Ds = base + ox * M[:, 0] + oy * M[:, 1]
                    ds, os_, fs = self._trace_list(C, Ds, objects, ground)
                    acc += self._shade(Ds, C, ds, os_, fs, 2 * focal)
                col[idx] = acc * 0.25
        rgb = np.clip(col.reshape(height, width, 3) + 0.5, 0, 255).astype(np.uint8)
        return rgb, oid.astype(np.int32), depth.astype(np.float32)

    def render_ids(self, K: np.ndarray, R: np.ndarray, t: np.ndarray, width: int, height: int, *,
                   objects: Sequence[int] | None = None, ground: bool = True
                   ) -> tuple[np.ndarray, np.ndarray]:
        """Only the geometry of :meth:`render`: ``(ids int32, depth float32)`` at pixel centres."""
        _, _, depth, oid, _ = self._trace(K, R, t, width, height, objects, ground)
        return oid.astype(np.int32), depth.astype(np.float32)

    def visibility(self, K: np.ndarray, R: np.ndarray, t: np.ndarray, width: int, height: int
                   ) -> tuple[np.ndarray, np.ndarray, float]:
        """(visible target mask, unoccluded target silhouette, visible fraction) for a view
        (``cam_from_object`` R, t)."""
        ids, _ = self.render_ids(K, R, t, width, height)
        full, _ = self.render_ids(K, R, t, width, height, objects=[0], ground=False)
        vis = ids == ID_TARGET
        sil = full == ID_TARGET
        n = int(sil.sum())
        return vis, sil, (float(vis.sum()) / n if n else 0.0)

    @property
    def corners(self) -> np.ndarray:
        """(8, 3) target box corners; bit 0 / 1 / 2 of the index selects bbox_max for x / y / z."""
        lo, hi = self.bbox_min, self.bbox_max
        return np.array([[hi[0] if k & 1 else lo[0], hi[1] if k & 2 else lo[1], hi[2] if k & 4 else lo[2]]
                         for k in range(8)])

    @property
    def diameter(self) -> float:
        return float(np.linalg.norm(self.bbox_max - self.bbox_min))

    def object_info(self) -> dict[str, Any]:
        return {"kind": "box", "bbox_min": self.bbox_min.tolist(), "bbox_max": self.bbox_max.tolist(),
                "size": self.target_size.tolist(), "corners": self.corners.tolist(),
                "diameter": self.diameter}


def make_scene(config: SceneConfig | None = None) -> Scene:
    """Build the scene (objects and textures) of ``config`` without rendering or writing anything."""
    return Scene(config or SceneConfig())


# ------------------------------------------------------------------------------------------------------
# Views and files
# ------------------------------------------------------------------------------------------------------
def _mask_box(mask: np.ndarray) -> list[int]:
    ys, xs = np.nonzero(mask)
    if xs.size == 0:
        return [0, 0, 0, 0]
    return [int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1]


def _sample_view(scene: Scene, rng: np.random.Generator, az_deg: float, el_deg: float, radius: float,
                 K: np.ndarray, width: int, height: int, min_visible: float, jitter: bool = True,
                 max_el: float = 80.0):
    """Draw jittered poses around (az, el, radius) until the target is visible enough and inside the
    frame; returns (R, t, vis, sil, fraction)."""
    cfg = scene.config
    for attempt in range(40):
        el = min(el_deg + 4.0 * (attempt // 6), max_el)
        az = az_deg + (rng.uniform(-1, 1) * cfg.azimuth_jitter_deg if jitter else 0.0)
        if attempt:
            az += rng.uniform(-1, 1) * min(3.0 * attempt, 25.0)
            el += rng.uniform(-3, 3)
        r = radius * (1 + rng.uniform(-cfg.radius_jitter, cfg.radius_jitter))
        dirn = rng.normal(size=3)
        dirn /= np.linalg.norm(dirn)
        L = dirn * cfg.lookat_jitter * rng.uniform(0, 1) ** (1 / 3)
        roll = rng.uniform(-1, 1) * cfg.roll_jitter_deg if jitter else 0.0
        el = float(np.clip(el, 1.0, max_el))
        R, t = orbit_camera(az, el, r, L, roll)
        C = -R.T @ t
        if any(np.all(s.normals @ C <= s.offsets + 0.05) for s in scene.solids):
            continue  # inside (or touching) an object
        vis, sil, frac = scene.visibility(K, R, t, width, height)
        border = sil[0].any() or sil[-1].any() or sil[:, 0].any() or sil[:, -1].any()
        if frac >= min_visible and not border and vis.sum() >= 64:
            return R, t, vis, sil, frac
    raise RuntimeError(f"could not find a view near azimuth {az_deg:.1f}, elevation {el_deg:.1f} that "
                       f"shows >= {min_visible:.0%} of the target; adjust the scene configuration")


def _pose_entry(name: str, mask_name: str, width: int, height: int, K: np.ndarray, R: np.ndarray,
                t: np.ndarray, vis: np.ndarray, sil: np.ndarray, frac: float) -> dict[str, Any]:
    return {
        "name": name, "width": int(width), "height": int(height), "K": np.asarray(K).tolist(),
        "cam_from_object": {"R": np.asarray(R).tolist(), "t": np.asarray(t).reshape(3).tolist()},
        "camera_center": (-np.asarray(R).T @ np.asarray(t).reshape(3)).tolist(),
        "mask": mask_name, "box": _mask_box(vis), "full_box": _mask_box(sil),
        "visible_fraction": float(frac),
    }


def _write_png(path: Path, img: np.ndarray) -> None:
    if img.ndim == 3:
        img = img[..., ::-1]
    if not cv2.imwrite(str(path), np.ascontiguousarray(img)):
        raise OSError(f"could not write {path}")


def _prepare_out(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()):
        if not overwrite:
            raise FileExistsError(f"{out} exists and is not empty (use overwrite)")
        pat = re.compile(r"^(\d+|prompt)\.png$")
        for sub in ("images", "gt_masks"):
            d = out / sub
            if d.is_dir():
                for p in d.iterdir():
                    if p.is_file() and pat.match(p.name):
                        p.unlink()
        for name in ("prompt.png", "gt.json"):
            if (out / name).is_file():
                (out / name).unlink()
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "gt_masks").mkdir(parents=True, exist_ok=True)


def generate_scene(out_dir: str | Path, config: SceneConfig | None = None, overwrite: bool = False
                   ) -> dict[str, Any]:
    """Render a scene and write ``OUT/images``, ``OUT/prompt.png``, ``OUT/gt_masks`` and ``OUT/gt.json``.

    Poses in the result are ``cam_from_object`` (``X_cam = R @ X_object + t``, OpenCV axes; the object
    frame is the target box frame).  Returns the gt dict exactly as written (lists, not arrays).  Raises
    ``FileExistsError`` when ``out_dir`` is not empty and ``overwrite`` is False.  Deterministic: the same
    config gives byte-identical files.
    """
    cfg = config or SceneConfig()
    out = Path(out_dir)
    _prepare_out(out, overwrite)
    scene = make_scene(cfg)
    rng = np.random.default_rng(np.random.SeedSequence([int(cfg.seed), 0xCA3]))
    W, H = cfg.width, cfg.height
    K = intrinsics(W, H, cfg.focal_factor)
    n = cfg.views
    digits = max(3, len(str(n - 1)))
    phase = rng.uniform(0, 360)
    el_lo, el_hi = cfg.elevation_deg
    el_phase = rng.uniform(0, 2 * np.pi)
    images = []
    for i in range(n):
        az = phase + 360.0 * i / n
        el = 0.5 * (el_lo + el_hi) + 0.5 * (el_hi - el_lo) * math.sin(4 * np.pi * i / n + el_phase)
        el = float(np.clip(el + rng.uniform(-3, 3), el_lo, el_hi))
        R, t, vis, sil, frac = _sample_view(scene, rng, az, el, cfg.radius, K, W, H,
                                            cfg.min_visible_fraction, max_el=max(el_hi, 75.0))
        rgb, _, _ = scene.render(K, R, t, W, H)
        name = f"{i:0{digits}d}.png"
        _write_png(out / "images" / name, rgb)
        _write_png(out / "gt_masks" / name, vis.astype(np.uint8) * 255)
        images.append(_pose_entry(name, f"gt_masks/{name}", W, H, K, R, t, vis, sil, frac))
    # prompt: an extra view half-way between the first two image azimuths, tightly cropped
    pr = cfg.prompt_radius if cfg.prompt_radius is not None else 0.85 * cfg.radius
    R, t, vis, sil, frac = _sample_view(scene, rng, phase + 180.0 / n, cfg.prompt_elevation_deg, pr, K,
                                        W, H, cfg.prompt_min_visible_fraction, jitter=False)
    rgb, _, _ = scene.render(K, R, t, W, H)
    bx0, by0, bx1, by1 = _mask_box(vis)
    m = int(round(cfg.prompt_margin * max(bx1 - bx0, by1 - by0))) + 2
    x0, y0, x1, y1 = max(0, bx0 - m), max(0, by0 - m), min(W, bx1 + m), min(H, by1 + m)
    Kp = K.copy()
    Kp[0, 2] -= x0
    Kp[1, 2] -= y0
    pvis, psil = vis[y0:y1, x0:x1], sil[y0:y1, x0:x1]
    _write_png(out / "prompt.png", rgb[y0:y1, x0:x1])
    _write_png(out / "gt_masks" / "prompt.png", pvis.astype(np.uint8) * 255)
    prompt = _pose_entry("prompt.png", "gt_masks/prompt.png", x1 - x0, y1 - y0, Kp, R, t, pvis, psil, frac)
    prompt.update({"source_box": [x0, y0, x1, y1], "source_width": W, "source_height": H,
                   "source_K": K.tolist()})
    gt = {
        "units": UNITS,
        "convention": CONVENTION,
        "images": images,
        "prompt": prompt,
        "object": scene.object_info(),
        "ground": {"z": scene.ground_z},
        "distractors": [{"id": k + 1, "kind": s.kind, "vertices": s.vertices.tolist()}
                        for k, s in enumerate(scene.solids) if k > 0],
        "config": asdict(cfg),
    }
    (out / "gt.json").write_text(json.dumps(gt, indent=1) + "\n")
    return gt


def _arrays(entry: dict[str, Any]) -> None:
    entry["K"] = np.asarray(entry["K"], dtype=np.float64)
    entry["cam_from_object"]["R"] = np.asarray(entry["cam_from_object"]["R"], dtype=np.float64)
    entry["cam_from_object"]["t"] = np.asarray(entry["cam_from_object"]["t"], dtype=np.float64)
    entry["R"] = entry["cam_from_object"]["R"]
    entry["t"] = entry["cam_from_object"]["t"]
    for k in ("camera_center", "box", "full_box", "source_box", "source_K"):
        if k in entry:
            entry[k] = np.asarray(entry[k], dtype=np.float64)


def load_gt(out_dir: str | Path) -> dict[str, Any]:
    """Read ``OUT/gt.json`` with numpy arrays: per image / prompt ``K`` (3, 3), ``R`` (3, 3) and ``t`` (3,)
    (``cam_from_object``: ``X_cam = R @ X_object + t``; also under ``entry["cam_from_object"]``), boxes,
    and ``object`` bbox_min / bbox_max / corners as arrays.  ``entry["path"]`` / ``entry["mask_path"]`` are
    absolute paths of the image and its gt mask."""
    out = Path(out_dir)
    gt = json.loads((out / "gt.json").read_text())
    for e in gt["images"]:
        _arrays(e)
        e["path"] = str(out / "images" / e["name"])
        e["mask_path"] = str(out / e["mask"])
    _arrays(gt["prompt"])
    gt["prompt"]["path"] = str(out / gt["prompt"]["name"])
    gt["prompt"]["mask_path"] = str(out / gt["prompt"]["mask"])
    for k in ("bbox_min", "bbox_max", "corners", "size"):
        gt["object"][k] = np.asarray(gt["object"][k], dtype=np.float64)
    for d in gt.get("distractors", []):
        d["vertices"] = np.asarray(d["vertices"], dtype=np.float64)
    return gt


def load_mask(entry: dict[str, Any]) -> np.ndarray:
    """The gt visible mask of a ``load_gt`` image / prompt entry as (H, W) bool."""
    m = cv2.imread(entry["mask_path"], cv2.IMREAD_GRAYSCALE)
    if m is None:
        raise FileNotFoundError(entry["mask_path"])
    return m > 127


def cam_from_object(entry: dict[str, Any]):
    """``pycolmap.Rigid3d`` cam_from_object of a ``load_gt`` entry (X_cam = R @ X_object + t)."""
    import pycolmap

    return pycolmap.Rigid3d(pycolmap.Rotation3d(np.asarray(entry["R"])), np.asarray(entry["t"]))
