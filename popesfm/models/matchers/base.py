"""What every matcher backend shares: the :class:`Matcher` interface, :class:`MatcherConfig`, each backend's
static defaults (:class:`BackendInfo`), the network cache, resizing / masks / in-plane rotation, and
:class:`BaseMatcher`, which does the resizing, masking and coordinate mapping around a backend's
``_match_resized`` (conventions: :mod:`popesfm.models.matchers`).
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import cv2
import numpy as np

from ...types import Matches
from .. import weights as _weights

# Images whose extracted features each sparse matcher remembers (about 1 MB each at 4096 keypoints).
FEATURE_CACHE_SIZE = 96


@runtime_checkable
class Matcher(Protocol):
    """Finds correspondences between two RGB images (conventions: :mod:`popesfm.models.matchers`)."""

    name: str

    def match(
        self,
        image0: np.ndarray,
        image1: np.ndarray,
        mask0: np.ndarray | None = None,
        mask1: np.ndarray | None = None,
        rotation: float = 0.0,
    ) -> Matches:
        """Match ``image0`` (H0, W0, 3) uint8 RGB to ``image1``; optional (H, W) bool masks restrict keypoints.

        ``rotation`` (degrees, counter-clockwise on screen): ``image1`` is described turned by this angle
        about its centre (see :func:`rotation_canvas`); the keypoints are returned in the upright image's
        pixels as always.
        """
        ...


@dataclass
class MatcherConfig:
    """Settings of a matcher; ``None`` means the backend's own default (listed in ``BACKENDS``)."""

    max_size: int = 1024  # longest image side after the internal resize (larger images are downscaled)
    min_size: int = 512  # smaller images are upscaled so that their longest side is at least this
    max_keypoints: int | None = None  # detector budget per image (disk/aliked 2048, xfeat/xfeat-star 4096, sift 4096)
    filter_threshold: float | None = None  # minimum confidence of a returned match (popesfm.models.matchers)
    # detector score threshold (xfeat 0.05; disk 0.0; aliked 0.0 = its top-k mode: the max_keypoints best
    # maxima, which suits weakly textured, upscaled object crops far better than kornia's 0.2)
    detection_threshold: float | None = None
    ratio: float = 0.8  # Lowe ratio of the sift backend


@dataclass(frozen=True)
class BackendInfo:
    """Static description of one matcher backend."""

    name: str
    weights: tuple[str, ...]  # registry keys in popesfm.models.weights
    description: str
    divisor: int = 8  # internal image sides are multiples of this
    max_keypoints: int = 2048
    filter_threshold: float = 0.1
    detection_threshold: float = 0.0
    half: bool = True  # runs under float16 autocast on CUDA when ModelConfig.half is set


# ----------------------------------------------------------------------------------------------------
# Model cache: one loaded network per (network part, device, weight file).
# ----------------------------------------------------------------------------------------------------
_MODEL_CACHE: dict[tuple, Any] = {}
_CACHE_LOCK = threading.Lock()


def clear_model_cache() -> None:
    """Forget every loaded network (they are reloaded on next use)."""
    with _CACHE_LOCK:
        _MODEL_CACHE.clear()


def _cached(key: tuple, loader: Callable[[], Any]) -> Any:
    with _CACHE_LOCK:
        if key not in _MODEL_CACHE:
            _MODEL_CACHE[key] = loader()
        return _MODEL_CACHE[key]


# ----------------------------------------------------------------------------------------------------
# Resizing and masks
# ----------------------------------------------------------------------------------------------------
def _scaled_size(w: int, h: int, max_size: int, min_size: int) -> tuple[int, int]:
    longest = max(w, h)
    s = min(max(longest, min_size), max_size) / longest
    return max(1, int(round(w * s))), max(1, int(round(h * s)))


def resize_for_matching(
    image: np.ndarray, max_size: int, min_size: int, divisor: int = 1
) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """Scale ``image`` (one factor for both axes) so its longest side is in [min_size, max_size], then pad it
    at the right and bottom (replicating the border) to multiples of ``divisor``.

    Returns the new image, the per-axis scale ``(sx, sy)`` (a COLMAP pixel coordinate maps as
    ``p_new = p * (sx, sy)``; cv2.resize keeps pixel centres consistent with that) and the (width, height)
    of the scaled image without the padding.
    """
    h, w = image.shape[:2]
    nw, nh = _scaled_size(w, h, max_size, min_size)
    if (nw, nh) != (w, h):
        interp = cv2.INTER_AREA if nw * nh < w * h else cv2.INTER_LINEAR
        image = cv2.resize(image, (nw, nh), interpolation=interp)
    d = max(1, int(divisor))
    pw, ph = -nw % d, -nh % d
    if pw or ph:
        image = cv2.copyMakeBorder(image, 0, ph, 0, pw, cv2.BORDER_REPLICATE)
    return image, np.array([nw / w, nh / h]), (nw, nh)


def prepare_mask(
    mask: np.ndarray | None, valid_wh: tuple[int, int], padded_shape: tuple[int, ...]
) -> np.ndarray | None:
    """The user mask scaled to ``valid_wh`` and padded with False; None when there is neither mask nor padding."""
    ph, pw = padded_shape[:2]
    if mask is None and (pw, ph) == tuple(valid_wh):
        return None
    out = np.zeros((ph, pw), dtype=bool)
    vw, vh = valid_wh
    if mask is None:
        out[:vh, :vw] = True
    else:
        m = np.asarray(mask).astype(bool)
        if m.shape != (vh, vw):
            m = cv2.resize(m.astype(np.uint8), (vw, vh), interpolation=cv2.INTER_NEAREST).astype(bool)
        out[:vh, :vw] = m
    return out


def inside_mask(mask: np.ndarray | None, pts: np.ndarray, shape: tuple[int, ...] | None = None) -> np.ndarray:
    """(N,) bool: COLMAP points ``pts`` fall on a True pixel of ``mask`` (without a mask: inside ``shape``)."""
    if mask is None and shape is None:
        return np.ones(len(pts), dtype=bool)
    h, w = (mask.shape if mask is not None else shape)[:2]  # type: ignore[index]  # one of them is given
    pts = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
    fin = np.isfinite(pts).all(axis=1)
    ij = np.zeros((len(pts), 2), dtype=np.int64)
    ij[fin] = np.floor(pts[fin]).astype(np.int64)
    ok = fin & (ij[:, 0] >= 0) & (ij[:, 0] < w) & (ij[:, 1] >= 0) & (ij[:, 1] < h)
    if mask is None:
        return ok
    out = np.zeros(len(pts), dtype=bool)
    out[ok] = np.asarray(mask, dtype=bool)[ij[ok, 1], ij[ok, 0]]
    return out


def check_image(image: np.ndarray, which: str) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    if img.ndim != 3 or img.shape[2] not in (3, 4):
        raise ValueError(f"{which}: expected an (H, W, 3) RGB image, got shape {img.shape}")
    img = img[..., :3]
    if img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    if min(img.shape[:2]) < 1:
        raise ValueError(f"{which}: empty image {img.shape}")
    return np.ascontiguousarray(img)


# ----------------------------------------------------------------------------------------------------
# In-plane rotation
# ----------------------------------------------------------------------------------------------------
def rotation_canvas(shape: tuple[int, ...], angle: float, divisor: int = 1) -> tuple[np.ndarray, tuple[int, int]]:
    """The in-plane rotation of an (H, W) image by ``angle`` degrees (counter-clockwise on screen) about its
    centre, onto a canvas that holds all of it: (2x3 affine in pixel-index coordinates, pixel centres at
    integers, as ``cv2.warpAffine`` takes it; (width, height) of the canvas, multiples of ``divisor``).

    Multiples of 90 degrees map the pixel grid onto itself exactly (no interpolation); other angles give a
    larger canvas, so nothing of the image is cut off and its scale is unchanged.
    """
    h, w = shape[:2]
    a = np.radians(float(angle) % 360.0)
    c, s = np.cos(a), np.sin(a)
    c, s = (round(c), round(s)) if abs(c * s) < 1e-9 else (c, s)  # exact for multiples of 90 degrees
    d = max(1, int(divisor))
    cw = int(np.ceil(abs(w * c) + abs(h * s) - 1e-6))
    ch = int(np.ceil(abs(w * s) + abs(h * c) - 1e-6))
    cw, ch = cw + (-cw % d), ch + (-ch % d)
    # screen coordinates (y down): counter-clockwise on screen is x' = c x + s y, y' = -s x + c y
    R = np.array([[c, s], [-s, c]], dtype=np.float64)
    src_c = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    dst_c = np.array([(cw - 1) / 2.0, (ch - 1) / 2.0])
    return np.hstack([R, (dst_c - R @ src_c)[:, None]]), (cw, ch)


def affine_points(A: np.ndarray, pts: np.ndarray, inverse: bool = False) -> np.ndarray:
    """Apply the pixel-index affine ``A`` (or its inverse) to COLMAP points (pixel centres at +0.5)."""
    if inverse:
        A = cv2.invertAffineTransform(np.asarray(A, dtype=np.float64))
    p = np.asarray(pts, dtype=np.float64).reshape(-1, 2) - 0.5
    return p @ A[:, :2].T + A[:, 2] + 0.5


def rotate_image(image: np.ndarray, mask: np.ndarray | None, angle: float, divisor: int):
    """(rotated image, rotated mask or None, affine A, canvas (w, h)); outside the image: black, mask False."""
    A, (cw, ch) = rotation_canvas(image.shape, angle, divisor)
    img = cv2.warpAffine(image, A, (cw, ch), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    # where the image is: its own mask (or all of it), rotated with the same map
    m8 = np.ones(image.shape[:2], np.uint8) if mask is None else np.asarray(mask).astype(np.uint8)
    m = cv2.warpAffine(m8, A, (cw, ch), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0) > 0
    return img, m, A, (cw, ch)


class BaseMatcher:
    """Resizing, masks, coordinate mapping and device handling shared by every backend.

    A backend is a subclass with its defaults in the class attribute ``info`` (a :class:`BackendInfo`); the
    :class:`MatcherConfig` given here overrides them where its fields are not None.
    """

    info: BackendInfo

    def __init__(self, cfg: MatcherConfig, device: str, half: bool, allow_download: bool) -> None:
        info = self.info
        self.name = info.name
        self.cfg = cfg
        self.device = device
        self.half = bool(half) and info.half and device.startswith("cuda")
        self.allow_download = allow_download
        self.max_keypoints = cfg.max_keypoints if cfg.max_keypoints is not None else info.max_keypoints
        self.filter_threshold = cfg.filter_threshold if cfg.filter_threshold is not None else info.filter_threshold
        self.detection_threshold = (
            cfg.detection_threshold if cfg.detection_threshold is not None else info.detection_threshold
        )
        # Resolve weights now: a missing file fails at build time, with the one-line MissingWeightsError.
        self.weight_paths = {k: _weights.resolve(k, allow_download=allow_download) for k in info.weights}
        # Per-image features of the sparse backends, keyed by the pixels and the mask (LRU): an image matched
        # in several pairs (the prompt against each re-ranked crop, a view in its k pairs) is extracted once.
        self._features: OrderedDict = OrderedDict()
        self.feature_cache_size = FEATURE_CACHE_SIZE

    def __repr__(self) -> str:
        return f"<Matcher {self.name} on {self.device}>"

    # -- helpers for subclasses ------------------------------------------------------------------------
    def _model(self, part: str, loader: Callable[[], Any], path=None) -> Any:
        """The network ``part`` (e.g. "disk", "lightglue-disk"), loaded once per (part, device, file) and shared
        by every matcher (xfeat and xfeat-star share one XFeat)."""
        return _cached((part, self.device, str(path)), loader)

    def _autocast(self):
        import contextlib

        import torch

        if self.half:
            return torch.autocast(device_type="cuda", dtype=torch.float16)
        return contextlib.nullcontext()

    def _to_tensor(self, image: np.ndarray, gray: bool = False):
        import torch

        if not image.flags.writeable:  # e.g. a cached, read-only array: torch wants a writable buffer
            image = image.copy()
        t = torch.from_numpy(image).to(self.device).permute(2, 0, 1)[None].float() / 255.0
        if gray:
            t = 0.299 * t[:, 0:1] + 0.587 * t[:, 1:2] + 0.114 * t[:, 2:3]
        return t

    def _mask_tensor(self, mask: np.ndarray | None):
        import torch

        if mask is None:
            return None
        return torch.from_numpy(np.ascontiguousarray(mask)).to(self.device)

    # -- the public call ------------------------------------------------------------------------------
    def match(
        self,
        image0: np.ndarray,
        image1: np.ndarray,
        mask0: np.ndarray | None = None,
        mask1: np.ndarray | None = None,
        rotation: float = 0.0,
    ) -> Matches:
        import torch

        rotation = float(rotation) % 360.0
        if not np.isfinite(rotation):
            raise ValueError(f"rotation must be a finite angle in degrees, got {rotation!r}")

        image0 = check_image(image0, "image0")
        image1 = check_image(image1, "image1")
        for m, im, which in ((mask0, image0, "mask0"), (mask1, image1, "mask1")):
            if m is not None and np.asarray(m).shape != im.shape[:2]:
                raise ValueError(f"{which} has shape {np.asarray(m).shape}, its image {im.shape[:2]}")
        from ..oom import with_oom_fallback

        size = [self.cfg.max_size]

        def attempt():
            r0, s0, v0 = resize_for_matching(image0, size[0], min(self.cfg.min_size, size[0]), self.info.divisor)
            r1, s1, v1 = resize_for_matching(image1, size[0], min(self.cfg.min_size, size[0]), self.info.divisor)
            m0 = prepare_mask(mask0, v0, r0.shape)
            m1 = prepare_mask(mask1, v1, r1.shape)
            if (m0 is not None and not m0.any()) or (m1 is not None and not m1.any()):
                return None
            with torch.inference_mode():
                if rotation:
                    return self._match_resized_rotated(r0, r1, m0, m1, rotation), s0, s1
                return self._match_resized(r0, r1, m0, m1), s0, s1

        def shrink():  # this pair only: the next pair tries the full size again
            longest = max(image0.shape[:2] + image1.shape[:2])
            current = min(max(longest, self.cfg.min_size), size[0])  # the longer side the network saw
            new = max(64, current // 2)
            if new >= current:
                return None
            size[0] = new
            return f"{new} px (longer side)"

        def to_cpu():  # for good, at the full size again: the networks are loaded once more, on the CPU
            self.device, self.half = "cpu", False
            size[0] = self.cfg.max_size

        res = with_oom_fallback(f"matcher {self.name}", attempt, shrink, to_cpu)
        if res is None:
            return Matches.empty()
        (k0, k1, conf), s0, s1 = res
        k0 = np.asarray(k0, dtype=np.float64).reshape(-1, 2) / s0
        k1 = np.asarray(k1, dtype=np.float64).reshape(-1, 2) / s1
        conf = np.clip(np.nan_to_num(np.asarray(conf, dtype=np.float64).reshape(-1)), 0.0, 1.0)
        # Final check in each image's own pixels: inside the image, inside the caller's mask, confident enough.
        keep = (
            inside_mask(mask0, k0, image0.shape[:2])
            & inside_mask(mask1, k1, image1.shape[:2])
            & (conf > self.filter_threshold)
        )
        return Matches(k0[keep], k1[keep], conf[keep])

    def _match_resized(self, image0, image1, mask0, mask1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Match the resized images; return COLMAP keypoints in resized coordinates and confidences."""
        raise NotImplementedError

    def _match_resized_rotated(self, image0, image1, mask0, mask1, rotation: float):
        """:meth:`_match_resized` with ``image1`` turned by ``rotation`` degrees; keypoints of the upright image.

        Generic version: the turned image is matched and its keypoints are mapped back, so they differ from
        the upright image's own (as they already do per pair for the semi-dense backends).  The sparse
        LightGlue backends override this to keep each image's upright keypoints (see there).
        """
        img, m, A, _ = rotate_image(image1, mask1, rotation, self.info.divisor)
        k0, k1, conf = self._match_resized(image0, img, mask0, m)
        return k0, affine_points(A, k1, inverse=True), conf
