"""Global descriptors for retrieval: one L2-normalised vector per (masked) image crop.

``embed(images, masks=None) -> (N, D)`` float32, rows of unit norm, so that cosine similarity is a dot
product. ``images`` are crops (H, W, 3) uint8 RGB of any size; ``masks`` (H, W) bool of the same size
restrict the descriptor to the object's pixels (None = the whole crop). ``embed_regions(image, masks)``
describes several regions of one full image (the proposals of a segmenter) in one call; backends that can
reuse a full-image computation (``sam-pool``) do so, the others crop each region's box enlarged by
``DescriptorParams.crop_enlarge`` and call ``embed``.

Backends (``ModelConfig.descriptor`` / ``--descriptor``):

* ``color`` (offline default, chosen on LM-O with ``pipelines/bench_retrieval.py``; see docs/benchmarks.md,
  "Retrieval descriptor"): HSV joint colour histogram plus uniform local-binary-pattern texture histograms,
  both over the mask, Hellinger-normalised. No weights.
* ``sam-pool``: the segmenter's own image-encoder embedding (MobileSAM by default) averaged under the mask.
  Regions of a full image pool that image's embedding, which is already cached by the segmenter, so it is
  nearly free; a stand-alone crop (the prompt) is pasted at a fixed size into an encoder canvas.
* ``disk-pool``: DISK dense descriptors (weights of ``lightglue-disk/disk``) averaged under the mask.
* ``dinov2`` (the POPE paper's): DINOv2 ViT-S/14 [CLS] token (timm ``vit_small_patch14_dinov2``), weights
  ``dinov2_vits14_pretrain.pth`` (registry key ``dinov2-vits14``) from a path / cache / download; masked
  pixels are set to black before embedding.
* combinations ``a+b`` (e.g. ``color+sam-pool``): each part L2-normalised and weighted equally, so the
  cosine of the combination is the mean of the parts' cosines.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import cv2
import numpy as np

from ..crop import mask_box
from . import weights as _weights


@dataclass(frozen=True)
class DescriptorParams:
    """Constants of the descriptors (defaults chosen with pipelines/bench_retrieval.py on LM-O)."""

    crop_enlarge: float = 0.3  # embed_regions: each region's box is enlarged by this fraction (as POPE)
    # color: histograms over the mask of a crop resized so its longest side is color_size
    color_size: int = 128
    hue_bins: int = 16
    sat_bins: int = 4
    val_bins: int = 4
    lbp_radii: tuple[int, ...] = (1, 2)  # uniform LBP with 8 neighbours at these radii (texture)
    texture_weight: float = 0.5  # share of the texture part in the colour-texture cosine
    # sam-pool: a stand-alone crop is pasted with this longest side into an encoder canvas
    sam_crop_long_side: int = 128  # measured best of 128 / 640 (docs/benchmarks.md)
    # disk-pool: crops resized so that their longest side is this (rounded to a multiple of 16)
    disk_size: int = 256
    # dinov2
    dinov2_size: int = 224


@runtime_checkable
class GlobalDescriptor(Protocol):
    """A retrieval descriptor: ``embed`` returns (N, D) float32 rows of unit L2 norm."""

    name: str

    def embed(self, images: Sequence[np.ndarray], masks: Sequence[np.ndarray | None] | None = None) -> np.ndarray:
        """Descriptors of crops (H, W, 3) uint8 RGB, restricted to their masks (H, W) bool when given."""

    def embed_regions(
        self, image: np.ndarray, masks: Sequence[np.ndarray | None], boxes: Sequence[np.ndarray] | None = None
    ) -> np.ndarray:
        """Descriptors of regions of one full image (masks (H, W) bool of the full image and/or boxes)."""


# ------------------------------------------------------------------------------------------------ helpers
def l2n(x: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    x = np.asarray(x, dtype=np.float32)
    return (x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), eps)).astype(np.float32)


def enlarge_box(box: np.ndarray, frac: float) -> np.ndarray:
    """Box (x0, y0, x1, y1) grown by ``frac`` of its width / height in total, about its centre."""
    x0, y0, x1, y1 = np.asarray(box, dtype=np.float64)
    cx, cy, w, h = (x0 + x1) / 2, (y0 + y1) / 2, (x1 - x0) * (1 + frac), (y1 - y0) * (1 + frac)
    return np.array([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2])


def crop_box(
    image: np.ndarray, box: np.ndarray, mask: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray | None]:
    """Pixels of ``image`` inside ``box`` (COLMAP corner coordinates, rounded outward); outside = black."""
    h, w = image.shape[:2]
    x0, y0 = int(np.floor(box[0])), int(np.floor(box[1]))
    x1, y1 = max(int(np.ceil(box[2])), x0 + 1), max(int(np.ceil(box[3])), y0 + 1)
    out = np.zeros((y1 - y0, x1 - x0) + image.shape[2:], image.dtype)
    mo = None if mask is None else np.zeros((y1 - y0, x1 - x0), bool)
    sx0, sy0, sx1, sy1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    if sx1 > sx0 and sy1 > sy0:
        out[sy0 - y0 : sy1 - y0, sx0 - x0 : sx1 - x0] = image[sy0:sy1, sx0:sx1]
        if mask is not None and mo is not None:
            mo[sy0 - y0 : sy1 - y0, sx0 - x0 : sx1 - x0] = mask[sy0:sy1, sx0:sx1]
    return out, mo


def _check(images: Sequence[np.ndarray], masks) -> list[np.ndarray | None]:
    if masks is None:
        masks = [None] * len(images)
    if len(masks) != len(images):
        raise ValueError(f"{len(images)} images but {len(masks)} masks")
    out = []
    for im, m in zip(images, masks):
        im = np.asarray(im)
        if im.ndim != 3 or im.shape[2] != 3 or im.dtype != np.uint8:
            raise ValueError(f"expected (H, W, 3) uint8 RGB crops, got {im.shape} {im.dtype}")
        if m is not None:
            m = np.asarray(m, dtype=bool)
            if m.shape != im.shape[:2]:
                raise ValueError(f"mask shape {m.shape} differs from image shape {im.shape[:2]}")
            if not m.any():
                m = None  # an empty mask describes the whole crop rather than nothing
        out.append(m)
    return out


def _resize_long(image: np.ndarray, mask: np.ndarray | None, size: int, multiple: int = 1):
    h, w = image.shape[:2]
    s = size / max(h, w)
    nh = max(multiple, int(round(h * s / multiple)) * multiple)
    nw = max(multiple, int(round(w * s / multiple)) * multiple)
    interp = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
    im = cv2.resize(image, (nw, nh), interpolation=interp)
    m = None if mask is None else cv2.resize(mask.astype(np.uint8), (nw, nh), interpolation=cv2.INTER_NEAREST) > 0
    return im, m


class _RegionsByCrops:
    """Default ``embed_regions``: crop each region's box enlarged by ``params.crop_enlarge``."""

    params: DescriptorParams

    def embed_regions(
        self, image: np.ndarray, masks: Sequence[np.ndarray | None], boxes: Sequence[np.ndarray] | None = None
    ) -> np.ndarray:
        crops, cmasks = [], []
        n = len(masks) if masks is not None else len(boxes or [])
        for i in range(n):
            m = None if masks is None else masks[i]
            b: np.ndarray | None
            if boxes is not None:
                b = boxes[i]
            elif m is not None:  # the mask's box; an empty mask stands for the whole image
                b = mask_box(m)
                if b is None:
                    b = np.array([0.0, 0.0, m.shape[1], m.shape[0]])
            else:
                b = None
            if b is None:
                raise ValueError("embed_regions needs a mask or a box per region")
            c, cm = crop_box(image, enlarge_box(b, self.params.crop_enlarge), m)
            crops.append(c)
            cmasks.append(cm)
        return self.embed(crops, cmasks)  # type: ignore[attr-defined]


# ------------------------------------------------------------------------------------ colour + texture
class ColorTextureDescriptor(_RegionsByCrops):
    """HSV joint histogram (hue x saturation x value) + uniform LBP histograms, over the mask.

    Both parts are square-rooted (Hellinger kernel) and L2-normalised, then weighted so that the cosine
    of two descriptors is ``(1 - texture_weight) * colour cosine + texture_weight * texture cosine``.
    """

    def __init__(self, params: DescriptorParams | None = None, name: str = "color"):
        self.params = params or DescriptorParams()
        self.name = name

    def _one(self, image: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
        p = self.params
        im, m = _resize_long(image, mask, p.color_size)
        hsv = cv2.cvtColor(im, cv2.COLOR_RGB2HSV)  # H in [0, 180), S, V in [0, 256)
        m8 = None if m is None else m.astype(np.uint8)
        hist = cv2.calcHist(
            [hsv], [0, 1, 2], m8, [p.hue_bins, p.sat_bins, p.val_bins], [0, 180, 0, 256, 0, 256]
        ).ravel()
        colour = l2n(np.sqrt(hist / max(hist.sum(), 1.0)))
        parts = [np.sqrt(1.0 - p.texture_weight) * colour]
        if p.texture_weight > 0 and p.lbp_radii:
            from skimage.feature import local_binary_pattern

            gray = cv2.cvtColor(im, cv2.COLOR_RGB2GRAY)
            tex = []
            for r in p.lbp_radii:
                lbp = local_binary_pattern(gray, 8, r, method="uniform").astype(np.int64)  # values 0..9
                vals = lbp[m] if m is not None else lbp.ravel()
                h = np.bincount(vals, minlength=10).astype(np.float64)
                tex.append(np.sqrt(h / max(h.sum(), 1.0)))
            parts.append(np.sqrt(p.texture_weight) * l2n(np.concatenate(tex)))
        return np.concatenate(parts)

    def embed(self, images, masks=None) -> np.ndarray:
        masks = _check(images, masks)
        if not len(images):
            return np.zeros((0, self.dim), np.float32)
        return l2n(np.stack([self._one(np.asarray(im), m) for im, m in zip(images, masks)]))

    @property
    def dim(self) -> int:
        p = self.params
        return p.hue_bins * p.sat_bins * p.val_bins + (10 * len(p.lbp_radii) if p.texture_weight > 0 else 0)


# ------------------------------------------------------------------------------------------ sam-pool
def pool_feature_map(features: np.ndarray, stride: float, mask: np.ndarray) -> np.ndarray:
    """Mean of the cells of ``features`` (C, h, w) weighted by the fraction of each cell inside ``mask``.

    Cell (i, j) covers image pixels x in [j*stride, (j+1)*stride), y in [i*stride, (i+1)*stride).
    """
    c, fh, fw = features.shape
    H, W = mask.shape
    # fractional coverage of each cell: area-resize the mask padded to the cells' extent
    ph, pw = int(np.ceil(fh * stride)), int(np.ceil(fw * stride))
    pad = np.zeros((max(ph, H), max(pw, W)), np.float32)
    pad[:H, :W] = mask
    wgt = cv2.resize(pad[:ph, :pw], (fw, fh), interpolation=cv2.INTER_AREA)
    if wgt.sum() <= 1e-6:  # mask smaller than a cell: take the cell under its centroid
        ys, xs = np.nonzero(mask)
        wgt = np.zeros((fh, fw), np.float32)
        if len(xs):
            wgt[min(int(ys.mean() / stride), fh - 1), min(int(xs.mean() / stride), fw - 1)] = 1.0
        else:
            wgt[:] = 1.0
    f = features.reshape(c, -1)
    return (f @ wgt.ravel()) / wgt.sum()


class SamPoolDescriptor:
    """Mask-pooled image-encoder embedding of a SAM-family segmenter.

    ``embed_regions(image, masks)`` pools the full image's embedding (cached by the segmenter, shared with
    ``propose``) under each mask. ``embed(crops, masks)`` pastes each crop, resized so that its longest
    side is ``sam_crop_long_side`` (about the size of objects in a 640-pixel frame), into a canvas of the
    encoder's mean colour, encodes it (one encoder pass per crop) and pools under the mask.
    Channel vectors are L2-normalised per cell before pooling.
    """

    def __init__(self, segmenter: Any, params: DescriptorParams | None = None, name: str = "sam-pool"):
        self.segmenter = segmenter
        self.params = params or DescriptorParams()
        self.name = name

    @staticmethod
    def _normalise_cells(f: np.ndarray) -> np.ndarray:
        return f / np.maximum(np.linalg.norm(f, axis=0, keepdims=True), 1e-6)

    def embed_regions(
        self, image: np.ndarray, masks: Sequence[np.ndarray | None], boxes: Sequence[np.ndarray] | None = None
    ) -> np.ndarray:
        feats = self._normalise_cells(self.segmenter.image_features(image))
        stride = self.segmenter.feature_stride(image.shape)
        out = []
        n = len(masks) if masks is not None else len(boxes or [])
        for i in range(n):
            m = None if masks is None else masks[i]
            if m is None or not np.asarray(m).any():
                if boxes is None:
                    raise ValueError("embed_regions needs a non-empty mask or a box per region")
                b = np.asarray(boxes[i], float)
                m = np.zeros(image.shape[:2], bool)
                m[max(int(b[1]), 0) : max(int(np.ceil(b[3])), 0), max(int(b[0]), 0) : max(int(np.ceil(b[2])), 0)] = True
            out.append(pool_feature_map(feats, stride, np.asarray(m, bool)))
        return l2n(np.stack(out)) if out else np.zeros((0, feats.shape[0]), np.float32)

    def _canvas(self, crop: np.ndarray, mask: np.ndarray | None):
        from ..config import SAM_INPUT_SIZE

        side = int(getattr(self.segmenter.params, "input_long_side", SAM_INPUT_SIZE))
        im, m = _resize_long(crop, mask, min(self.params.sam_crop_long_side, side))
        mean = getattr(getattr(self.segmenter, "model", None), "pixel_mean", None)
        fill = np.asarray(mean.detach().cpu()).ravel() if mean is not None else np.array([124, 116, 104])
        canvas = np.empty((side, side, 3), np.uint8)
        canvas[:] = np.clip(np.round(fill), 0, 255).astype(np.uint8)
        h, w = im.shape[:2]
        y0, x0 = (side - h) // 2, (side - w) // 2
        canvas[y0 : y0 + h, x0 : x0 + w] = im
        full = np.zeros((side, side), bool)
        full[y0 : y0 + h, x0 : x0 + w] = True if m is None else m
        return canvas, full

    def embed(self, images, masks=None) -> np.ndarray:
        masks = _check(images, masks)
        out = []
        for im, m in zip(images, masks):
            canvas, cm = self._canvas(np.asarray(im), m)
            out.append(self.embed_regions(canvas, [cm])[0])
        return np.stack(out) if out else np.zeros((0, 256), np.float32)


# ------------------------------------------------------------------------------------------ disk-pool
_DISK_CACHE: dict[tuple, Any] = {}
_LOCK = threading.Lock()


def load_disk(device: str = "cpu", allow_download: bool = False):
    """kornia DISK with the weights of registry key ``lightglue-disk/disk`` (cached per device)."""
    path = _weights.resolve("lightglue-disk/disk", allow_download=allow_download)
    key = (str(path), device)
    with _LOCK:
        if key in _DISK_CACHE:
            return _DISK_CACHE[key]
    from kornia.feature import DISK

    from .checkpoint import load_checked, load_state_dict_file

    sd = load_state_dict_file(path, "disk")
    sd = sd.get("extractor", sd)
    model = DISK()
    load_checked(model, sd, "disk", path)
    model.eval().to(device)
    with _LOCK:
        _DISK_CACHE[key] = model
    return model


class DiskPoolDescriptor(_RegionsByCrops):
    """DISK dense descriptors of a crop (resized to ``disk_size``), L2-normalised per pixel, mask-averaged."""

    def __init__(
        self,
        device: str = "cpu",
        params: DescriptorParams | None = None,
        allow_download: bool = False,
        name: str = "disk-pool",
    ):
        self.params = params or DescriptorParams()
        self.device = device
        self.name = name
        self.model = load_disk(device, allow_download)

    def embed(self, images, masks=None) -> np.ndarray:
        import torch

        masks = _check(images, masks)
        out = []
        for im, m in zip(images, masks):
            r, rm = _resize_long(np.asarray(im), m, self.params.disk_size, multiple=16)
            x = torch.as_tensor(r, device=self.device).permute(2, 0, 1)[None].float() / 255.0
            with torch.inference_mode():
                _, desc = self.model.heatmap_and_dense_descriptors(x)
            d = torch.nn.functional.normalize(desc[0], dim=0).flatten(1)  # (128, H*W)
            w = (
                torch.ones(d.shape[1], device=self.device)
                if rm is None
                else torch.as_tensor(rm.ravel(), device=self.device).float()
            )
            out.append((d @ w / w.sum().clamp(min=1)).cpu().numpy())
        return l2n(np.stack(out)) if out else np.zeros((0, 128), np.float32)


# ------------------------------------------------------------------------------------------- dinov2
_DINO_CACHE: dict[tuple, Any] = {}


def build_dinov2_architecture(img_size: int = 224):
    import timm

    return timm.create_model("vit_small_patch14_dinov2", pretrained=False, img_size=img_size, num_classes=0)


def load_dinov2(device: str = "cpu", allow_download: bool = False, img_size: int = 224):
    """timm ViT-S/14 with the official DINOv2 checkpoint (registry key ``dinov2-vits14``), remapped to
    timm's names by timm's own filter (drops ``mask_token``, resamples ``pos_embed`` to ``img_size``)."""
    path = _weights.resolve("dinov2-vits14", allow_download=allow_download)
    key = (str(path), device, img_size)
    with _LOCK:
        if key in _DINO_CACHE:
            return _DINO_CACHE[key]
    from timm.models.vision_transformer import checkpoint_filter_fn

    from .checkpoint import load_checked, load_state_dict_file

    model = build_dinov2_architecture(img_size)
    sd = load_state_dict_file(path, "dinov2")
    try:
        sd = checkpoint_filter_fn(sd, model)
    except Exception as exc:
        raise _weights.MissingWeightsError(
            f"dinov2: weight file {path} is not a DINOv2 ViT-S/14 checkpoint ({type(exc).__name__})"
        ) from None
    load_checked(model, sd, "dinov2", path)
    model.eval().to(device)
    with _LOCK:
        _DINO_CACHE[key] = model
    return model


class DinoV2Descriptor(_RegionsByCrops):
    """DINOv2 ViT-S/14 [CLS] token of the crop resized to ``dinov2_size`` squared (ImageNet normalisation);
    pixels outside the mask are set to black first (as crops of masked proposals)."""

    MEAN = np.array([0.485, 0.456, 0.406], np.float32)
    STD = np.array([0.229, 0.224, 0.225], np.float32)

    def __init__(
        self,
        device: str = "cpu",
        params: DescriptorParams | None = None,
        allow_download: bool = False,
        half: bool = False,
        name: str = "dinov2",
    ):
        self.params = params or DescriptorParams()
        self.device = device
        self.name = name
        self.half = bool(half and device.startswith("cuda"))
        self.model = load_dinov2(device, allow_download, self.params.dinov2_size)

    def embed(self, images, masks=None) -> np.ndarray:
        import contextlib

        import torch

        masks = _check(images, masks)
        if not len(images):
            return np.zeros((0, 384), np.float32)
        s = self.params.dinov2_size
        batch = []
        for im, m in zip(images, masks):
            im = np.asarray(im)
            if m is not None:
                im = im * m[..., None].astype(np.uint8)
            r = cv2.resize(im, (s, s), interpolation=cv2.INTER_AREA if max(im.shape[:2]) > s else cv2.INTER_LINEAR)
            batch.append((r.astype(np.float32) / 255.0 - self.MEAN) / self.STD)
        from .oom import with_oom_fallback

        step = [32]

        def attempt():
            x = torch.as_tensor(np.stack(batch), device=self.device).permute(0, 3, 1, 2).contiguous()
            ctx = torch.autocast("cuda", dtype=torch.float16) if self.half else contextlib.nullcontext()
            out = []
            with torch.inference_mode(), ctx:
                for i in range(0, len(x), step[0]):
                    out.append(self.model.forward_features(x[i : i + step[0]])[:, 0].float().cpu().numpy())
            return out

        def shrink():
            if step[0] <= 1:
                return None
            step[0] = max(1, step[0] // 8)
            return f"batches of {step[0]}"

        def to_cpu():
            if self.device != "cpu":
                self.model = load_dinov2("cpu", False, self.params.dinov2_size)
            self.device, self.half = "cpu", False

        return l2n(np.concatenate(with_oom_fallback(f"descriptor {self.name}", attempt, shrink, to_cpu)))


# ------------------------------------------------------------------------------------------- combos
class CombinedDescriptor:
    """Concatenation of L2-normalised parts, each weighted 1/sqrt(n): cosine = mean of the parts' cosines."""

    def __init__(self, parts: list[Any], name: str):
        self.parts = parts
        self.name = name

    def _join(self, embs: list[np.ndarray]) -> np.ndarray:
        return l2n(np.concatenate([e / np.sqrt(len(embs)) for e in embs], axis=1))

    def embed(self, images, masks=None) -> np.ndarray:
        return self._join([p.embed(images, masks) for p in self.parts])

    def embed_regions(self, image, masks, boxes=None) -> np.ndarray:
        return self._join([p.embed_regions(image, masks, boxes) for p in self.parts])


# ------------------------------------------------------------------------------------------ registry
_BACKENDS: dict[str, tuple[list[str], str]] = {
    "color": ([], "HSV colour histogram + LBP texture over the mask (no weights)"),
    "sam-pool": (["mobilesam"], "segmenter image-encoder embedding averaged under the mask"),
    "disk-pool": (["lightglue-disk/disk"], "DISK dense descriptors averaged under the mask"),
    "dinov2": (["dinov2-vits14"], "DINOv2 ViT-S/14 [CLS] (the POPE paper's descriptor)"),
}
DEFAULT_DESCRIPTOR = "color"


def build_descriptor(
    name: str | None = None, config: Any = None, segmenter: Any = None, params: DescriptorParams | None = None
):
    """The descriptor ``name`` (default ``config.descriptor``); ``a+b`` combines backends.

    ``sam-pool`` uses ``segmenter`` (or builds ``config.segmenter``) so it shares the segmenter's cached
    image embeddings. Raises :class:`popesfm.models.weights.MissingWeightsError` when weights are missing.
    """
    from ..config import ModelConfig
    from ..device import get_device

    config = config or ModelConfig()
    name = name or config.descriptor or DEFAULT_DESCRIPTOR
    params = params or DescriptorParams()
    parts = name.split("+")
    for p in parts:
        if p not in _BACKENDS:
            raise ValueError(f"unknown descriptor {p!r}; known: {', '.join(_BACKENDS)} (combine with '+')")
    if config.weights:
        _weights.set_explicit(config.weights)
    device = get_device(config.device)
    built: list[Any] = []
    for p in parts:
        if p == "color":
            built.append(ColorTextureDescriptor(params))
        elif p == "sam-pool":
            if segmenter is None:
                from .segmenters import build_segmenter

                segmenter = build_segmenter(config.segmenter, config)
            built.append(SamPoolDescriptor(segmenter, params))
        elif p == "disk-pool":
            built.append(DiskPoolDescriptor(device, params, config.allow_download))
        elif p == "dinov2":
            built.append(DinoV2Descriptor(device, params, config.allow_download, config.half))
    return built[0] if len(built) == 1 else CombinedDescriptor(built, name)


def available_backends() -> list[dict]:
    """One row per descriptor: kind, name, default, weights, available, source, description."""
    rows = []
    for name, (keys, desc) in _BACKENDS.items():
        hits = []
        for k in keys:
            try:
                hits.append(_weights.locate(k))
            except _weights.MissingWeightsError:
                hits.append(None)
        ok = all(h is not None for h in hits)
        if not keys:
            source = "no weights needed"
        elif ok:
            source = "; ".join(f"{h[0]}: {h[1]}" for h in hits if h is not None)
        else:
            source = "weights missing: " + "; ".join(
                _weights.how_to_provide(k) for k, h in zip(keys, hits) if h is None
            )
        rows.append(
            {
                "kind": "descriptor",
                "name": name,
                "default": name == DEFAULT_DESCRIPTOR,
                "weights": keys,
                "available": ok,
                "source": source,
                "description": desc,
            }
        )
    return rows
