"""Textures of the synthetic scenes: crops of scikit-image's bundled sample photos blended with procedural
texture for the object faces, a tileable ground texture, a sky panorama, and their mip pyramids.

Every texture is drawn from the ``numpy.random.Generator`` passed in, so a scene's seed fixes it.
"""

from __future__ import annotations

from functools import cache
from pathlib import Path

import cv2
import numpy as np

MIP_LEVELS = 5  # object face textures: levels 0..MIP_LEVELS (sizes are multiples of 2**MIP_LEVELS)

# Bundled scikit-image sample photos (shipped inside the wheel, no download needed).
TARGET_PHOTOS = ("astronaut", "coffee", "chelsea", "rocket", "immunohistochemistry", "motorcycle")
DISTRACTOR_PHOTOS = ("retina", "hubble_deep_field", "camera", "coins", "text", "page", "cell")
_GROUND_PHOTOS = ("gravel", "grass", "brick")

_PHOTO_FILES = {
    "astronaut": "astronaut.png",
    "coffee": "coffee.png",
    "chelsea": "chelsea.png",
    "rocket": "rocket.jpg",
    "immunohistochemistry": "ihc.png",
    "motorcycle": "motorcycle_left.png",
    "retina": "retina.jpg",
    "hubble_deep_field": "hubble_deep_field.jpg",
    "camera": "camera.png",
    "coins": "coins.png",
    "moon": "moon.png",
    "text": "text.png",
    "page": "page.png",
    "cell": "cell.png",
    "clock": "clock_motion.png",
    "gravel": "gravel.png",
    "grass": "grass.png",
    "brick": "brick.png",
}


@cache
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


def _noise(
    rng: np.random.Generator, h: int, w: int, ch: int = 3, octaves: int = 6, base: int = 3, persistence: float = 0.6
) -> np.ndarray:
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


def _draw_marks(rng: np.random.Generator, img: np.ndarray, n: int, margin: int = 0, saturation: float = 1.0) -> None:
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
            pts = (np.array(p) + rng.integers(-size, size + 1, size=(k, 2))).astype(np.int32).reshape(-1, 1, 2)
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


def _photo_crop(rng: np.random.Generator, name: str, h: int, w: int, colourise: bool = True) -> np.ndarray:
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
    crop = np.ascontiguousarray(img[int(y0) : int(y0 + ch), int(x0) : int(x0 + cw)])
    crop = cv2.resize(crop, (w, h), interpolation=cv2.INTER_AREA)
    if crop.ndim == 2 and colourise:
        crop = _colourise(rng, crop)
    return crop.astype(np.float32)


def face_texture(rng: np.random.Generator, photo: str, h: int, w: int) -> np.ndarray:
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


def _periodic_noise(rng: np.random.Generator, n: int, ch: int, beta: float, fmin: float = 1.0) -> np.ndarray:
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


def ground_texture(rng: np.random.Generator, n: int = 1024) -> np.ndarray:
    """Tileable ground texture (n, n, 3) uint8: mirrored photo mosaic blended with periodic noise."""
    half = n // 2
    layers = []
    for name in _GROUND_PHOTOS:
        layers.append(_photo_crop(rng, name, half, half, colourise=False))
    wts = rng.dirichlet(np.ones(len(layers)))
    base = np.asarray(sum(float(wt) * layer for wt, layer in zip(wts, layers)))
    base = (base - base.mean()) / (base.std() + 1e-6)
    tile = np.concatenate(
        [np.concatenate([base, base[:, ::-1]], 1), np.concatenate([base[::-1], base[::-1, ::-1]], 1)], 0
    )[..., None]
    small = _periodic_noise(rng, 256, 3, beta=1.0)
    pad = 8
    big = cv2.resize(
        np.pad(small, ((pad, pad), (pad, pad), (0, 0)), mode="wrap"),
        ((256 + 2 * pad) * n // 256, (256 + 2 * pad) * n // 256),
        interpolation=cv2.INTER_CUBIC,
    )
    o = pad * n // 256
    big = big[o : o + n, o : o + n]
    # earthy base colour; photo detail as luminance, periodic noise as luminance + mild colour
    colour = rng.uniform([0.36, 0.31, 0.22], [0.55, 0.50, 0.42]).astype(np.float32)
    tint = rng.normal(0.0, 1.0, (3, 3)).astype(np.float32) * 0.025
    img = colour * (1.0 + 0.13 * tile + 0.12 * big[..., :1]) + big @ tint
    img = np.clip(img, 0, 1).astype(np.float32)
    _draw_marks(rng, img, 20, margin=40, saturation=0.35)
    return np.clip(img * 255 + 0.5, 0, 255).astype(np.uint8)


def sky_texture(rng: np.random.Generator, w: int = 1024, h: int = 256) -> np.ndarray:
    """Equirectangular sky (rows: zenith -> horizon), periodic in azimuth, float32 (h, w, 3) in [0, 1]."""
    clouds = _periodic_noise(rng, w, 1, beta=1.6)[:h, :, 0]
    rows = np.linspace(0.0, 1.0, h, dtype=np.float32)[:, None, None]  # 0 zenith, 1 horizon
    zen = np.array([0.30, 0.45, 0.78], np.float32)
    hor = np.array([0.78, 0.84, 0.90], np.float32)
    sky = zen * (1 - rows) + hor * rows
    sky = sky + 0.07 * np.clip(clouds, -2, 2)[..., None]
    return np.clip(sky, 0, 1).astype(np.float32)


def mip_pyramid(img: np.ndarray, levels: int) -> list[np.ndarray]:
    out = [img]
    for _ in range(levels):
        prev = out[-1]
        if prev.shape[0] < 2 or prev.shape[1] < 2:
            break
        out.append(cv2.resize(prev, (prev.shape[1] // 2, prev.shape[0] // 2), interpolation=cv2.INTER_AREA))
    return out


def bilinear_lookup(img: np.ndarray, x: np.ndarray, y: np.ndarray, border: int) -> np.ndarray:
    """Bilinear lookup of ``img`` at OpenCV coordinates (texel centres at integers): (n, 3) float32."""
    n = x.shape[0]
    cols = 1024
    rows = max(1, -(-n // cols))
    mx = np.zeros(rows * cols, np.float32)
    my = np.zeros(rows * cols, np.float32)
    mx[:n] = x
    my[:n] = y
    out = cv2.remap(img, mx.reshape(rows, cols), my.reshape(rows, cols), cv2.INTER_LINEAR, borderMode=border)
    return out.reshape(rows * cols, -1)[:n].astype(np.float32)
