"""Images in, intrinsics priors, masks: everything that touches input files.

Images are read lazily (one at a time, on demand) and returned as RGB uint8 arrays; 16-bit, grayscale,
RGBA and palette images are converted; EXIF orientation is honoured. Bad files raise :class:`ImageError`
with a one-line message naming the file.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

IMAGE_EXTENSIONS = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp"}


class ImageError(ValueError):
    """An input image is missing, unreadable or not an image (message names the file)."""


# Images with more pixels than this are refused (a per-view "failed" status naming the size): decoding one
# costs about 25 bytes per pixel at its peak (a 144-megapixel PNG: 3.7 GB), and the detector and the matcher
# see at most 1600 px / 640 px crops of it anyway. 100 megapixels holds every phone and DSLR frame but the
# largest sensor modes; downscale those first.
MAX_IMAGE_PIXELS = 100_000_000


def list_image_entries(folder: Path | str) -> tuple[list[Path], list[tuple[str, str]]]:
    """Image files of ``folder`` (by extension, sorted by name) and the image-named entries that cannot be
    files, with why (a symbolic-link loop, a broken link, a folder). Raises ImageError for a bad folder."""
    import errno
    import os
    import stat

    folder = Path(folder)
    if not folder.exists():
        raise ImageError(f"image folder does not exist: {folder}")
    if not folder.is_dir():
        raise ImageError(f"not a folder: {folder}")
    files, skipped = [], []
    for p in sorted(folder.iterdir()):
        if p.suffix.lower() not in IMAGE_EXTENSIONS or p.name.startswith("."):
            continue
        try:
            st = os.stat(p)
        except OSError as exc:
            known = {errno.ELOOP: "a symbolic-link loop", errno.ENOENT: "a broken symbolic link"}
            why = known.get(exc.errno or 0, exc.strerror or str(exc))
            skipped.append((p.name, f"skipped: {why}"))
            continue
        if stat.S_ISREG(st.st_mode):
            files.append(p)
        else:
            skipped.append((p.name, "skipped: not a regular file"))
    return files, skipped


def list_images(folder: Path | str) -> list[Path]:
    """Image files of ``folder`` (by extension, sorted by name). Raises ImageError when none exist."""
    files, _ = list_image_entries(folder)
    if not files:
        raise ImageError(f"no images (png, jpg, ...) in {folder}")
    return files


def _to_rgb_uint8(arr: np.ndarray) -> np.ndarray:
    if arr.dtype == np.uint16 or arr.dtype == np.int32 or arr.dtype == np.uint32:
        maxv = 65535.0 if arr.dtype == np.uint16 else float(max(arr.max(), 1))
        arr = np.clip(arr.astype(np.float64) / maxv * 255.0 + 0.5, 0, 255).astype(np.uint8)
    elif arr.dtype in (np.float32, np.float64):
        scale = 255.0 if arr.max() <= 1.0 else 1.0
        arr = np.clip(arr * scale + 0.5, 0, 255).astype(np.uint8)
    elif arr.dtype == bool:
        arr = arr.astype(np.uint8) * 255
    elif arr.dtype != np.uint8:
        arr = np.clip(arr, 0, 255).astype(np.uint8)
    if arr.ndim == 2:
        arr = np.repeat(arr[:, :, None], 3, axis=2)
    elif arr.ndim == 3 and arr.shape[2] == 4:
        rgb = arr[:, :, :3].astype(np.float32)
        a = arr[:, :, 3:4].astype(np.float32) / 255.0
        arr = (rgb * a + 0.0 * (1 - a)).astype(np.uint8) if (a < 1).any() else arr[:, :, :3]
    elif arr.ndim == 3 and arr.shape[2] == 2:  # LA
        arr = np.repeat(arr[:, :, :1], 3, axis=2)
    elif arr.ndim == 3 and arr.shape[2] == 1:
        arr = np.repeat(arr, 3, axis=2)
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise ValueError(f"unsupported image layout {arr.shape}")
    return np.ascontiguousarray(arr)


def load_image(path: Path | str, with_alpha: bool = False):
    """Read an image file as (H, W, 3) uint8 RGB, EXIF orientation applied.

    With ``with_alpha`` returns ``(rgb, alpha_mask_or_None)`` where the mask is True where alpha > 127
    (RGBA inputs such as NeRF renders carry an exact object mask). Raises :class:`ImageError`.
    """
    from PIL import Image, ImageOps, UnidentifiedImageError

    path = Path(path)
    if not path.exists():
        raise ImageError(f"image not found: {path}")
    if not path.is_file():
        raise ImageError(f"not a file: {path}")
    try:
        with _quiet_open(path) as im:
            _check_pixels(im.size[0], im.size[1], path)
            im = ImageOps.exif_transpose(im)
            im.load()
            alpha = None
            if im.mode == "P":
                im = im.convert("RGBA" if "transparency" in im.info else "RGB")
            if im.mode in ("RGBA", "LA", "PA"):
                alpha = np.asarray(im.getchannel("A")) > 127
                im = im.convert("RGBA")
                arr = np.asarray(im)
                arr = arr[:, :, :3].copy()
                if not alpha.all():  # composite on black so transparent areas carry no texture
                    arr[~alpha] = 0
            elif im.mode in ("I;16", "I;16B", "I;16L", "I") or im.mode == "F":
                arr = _to_rgb_uint8(np.asarray(im))
            else:
                arr = np.asarray(im.convert("RGB"))
    except ImageError:
        raise
    except UnidentifiedImageError:
        raise ImageError(f"not an image (or an unsupported format): {path}") from None
    except Image.DecompressionBombError:
        raise ImageError(
            f"image too large (its header claims over {Image.MAX_IMAGE_PIXELS} pixels; "
            f"corrupt, or downscale it first): {path}"
        ) from None
    except (OSError, SyntaxError, ValueError, EOFError, MemoryError) as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ImageError(f"cannot read image {path}: {msg}") from None
    arr = _to_rgb_uint8(arr)
    if arr.shape[0] < 8 or arr.shape[1] < 8:
        raise ImageError(f"image too small ({arr.shape[1]}x{arr.shape[0]}): {path}")
    if with_alpha:
        if alpha is not None and alpha.all():
            alpha = None
        return arr, alpha
    return arr


def image_size(path: Path | str) -> tuple[int, int]:
    """(width, height) after EXIF orientation, read from the header only."""
    from PIL import Image, UnidentifiedImageError

    try:
        with _quiet_open(path) as im:
            w, h = im.size
            _check_pixels(w, h, path)  # before anything past the header is read
            orient = im.getexif().get(0x0112, 1)
    except ImageError:
        raise
    except UnidentifiedImageError:
        raise ImageError(f"not an image (or an unsupported format): {path}") from None
    except Image.DecompressionBombError:
        raise ImageError(
            f"image too large (its header claims over {Image.MAX_IMAGE_PIXELS} pixels; "
            f"corrupt, or downscale it first): {path}"
        ) from None
    except FileNotFoundError:
        raise ImageError(f"image not found: {path}") from None
    except (OSError, SyntaxError, ValueError, EOFError) as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ImageError(f"cannot read image {path}: {msg}") from None
    return (h, w) if orient in (5, 6, 7, 8) else (w, h)


def _quiet_open(path: Path | str):
    """``PIL.Image.open`` without its DecompressionBombWarning: the size limit here is our own
    (:data:`MAX_IMAGE_PIXELS`, a one-line error per view), not a stray warning line."""
    import warnings

    from PIL import Image

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", Image.DecompressionBombWarning)
        return Image.open(path)


def _check_pixels(w: int, h: int, path: Path | str) -> None:
    if w * h > MAX_IMAGE_PIXELS:
        raise ImageError(
            f"image too large ({w}x{h}, {w * h / 1e6:.0f} megapixels; the limit is "
            f"{MAX_IMAGE_PIXELS / 1e6:.0f}): downscale it, e.g. to 6000 px on the longer side: {path}"
        )


def exif_focal_px(path: Path | str) -> float | None:
    """Focal length in pixels from EXIF (35 mm equivalent, or focal length + sensor resolution), or None."""
    try:
        with _quiet_open(path) as im:
            exif = im.getexif()
            w, h = im.size
            sub = exif.get_ifd(0x8769) if hasattr(exif, "get_ifd") else {}
    except Exception:
        return None
    f35 = sub.get(0xA405) or exif.get(0xA405)
    if f35:
        try:
            f35 = float(f35)
            if f35 > 0:
                return f35 / 36.0 * max(w, h)
        except (TypeError, ValueError):
            pass
    f_mm = sub.get(0x920A) or exif.get(0x920A)
    xres = sub.get(0xA20E)
    unit = sub.get(0xA210, 2)
    if f_mm and xres:
        try:
            f_mm, xres = float(f_mm), float(xres)
            per_mm = {2: 1 / 25.4, 3: 1 / 10.0, 4: 1.0}.get(int(unit), 1 / 25.4)
            return f_mm * xres * per_mm
        except (TypeError, ValueError, ZeroDivisionError):
            return None
    return None


@dataclass
class Intrinsics:
    """Pinhole intrinsics in COLMAP pixel convention; ``source`` says where they came from."""

    fx: float
    fy: float
    cx: float
    cy: float
    source: str = "given"

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    @staticmethod
    def from_K(K: np.ndarray, source: str = "given") -> Intrinsics:
        K = np.asarray(K, dtype=np.float64)
        return Intrinsics(K[0, 0], K[1, 1], K[0, 2], K[1, 2], source)


PRIOR_FOCAL_FACTOR = 1.2


def parse_intrinsics(text: str) -> Intrinsics:
    """Parse ``fx,fy,cx,cy`` (or ``f,cx,cy``); raises ValueError with a one-line message."""
    try:
        vals = [float(v) for v in str(text).replace(" ", "").split(",") if v != ""]
    except ValueError:
        raise ValueError(f"invalid intrinsics {text!r}: expected fx,fy,cx,cy (numbers)") from None
    if len(vals) == 3:
        vals = [vals[0], vals[0], vals[1], vals[2]]
    if len(vals) != 4:
        raise ValueError(f"invalid intrinsics {text!r}: expected 4 numbers fx,fy,cx,cy")
    if not all(np.isfinite(vals)) or vals[0] <= 0 or vals[1] <= 0 or vals[2] < 0 or vals[3] < 0:
        raise ValueError(f"invalid intrinsics {text!r}: focal lengths must be > 0 and the principal point >= 0")
    fx, fy, cx, cy = vals
    return Intrinsics(fx, fy, cx, cy, source="given")


# Plausible intrinsics relative to the image's longer side L: a focal length from 0.05 L (a field of view of
# about 170 degrees) to 50 L (about 1 degree), a principal point inside the image or within a quarter of its
# sides of it. A prompt is a crop, whose principal point can lie far outside it and whose focal length can
# be many crop widths (a small object upscaled), so its bounds are 200 times wider. Values beyond these are
# typing errors (``1e9``) that would otherwise abort the bundle adjuster.
FOCAL_RANGE = (0.05, 50.0)
PRINCIPAL_MARGIN = 0.25
CROP_FACTOR = 200.0


def check_intrinsics(intr: Intrinsics, width: int, height: int, what: str, crop: bool = False) -> None:
    """Raise ValueError (one line, naming ``what``) when ``intr`` cannot belong to a ``width`` x ``height``
    image (bounds above; ``crop``: a prompt crop's wider bounds)."""
    long_side = float(max(width, height))
    wide = CROP_FACTOR if crop else 1.0
    lo, hi = FOCAL_RANGE[0] / wide, FOCAL_RANGE[1] * wide
    for name, f in (("fx", intr.fx), ("fy", intr.fy)):
        if not lo * long_side <= f <= hi * long_side:
            raise ValueError(
                f"{what}: {name} = {f:g} px is not a focal length of a {width}x{height} image "
                f"(expected {lo * long_side:g} to {hi * long_side:g} px)"
            )
    m = PRINCIPAL_MARGIN * wide
    for name, c, side in (("cx", intr.cx, width), ("cy", intr.cy, height)):
        if not -m * side <= c <= (1 + m) * side:
            raise ValueError(
                f"{what}: {name} = {c:g} px is not near a {width}x{height} image (expected "
                f"{-m * side:g} to {(1 + m) * side:g} px)"
            )


def intrinsics_prior(path: Path | str | None, width: int, height: int) -> Intrinsics:
    """Documented prior: EXIF focal when present, else focal = 1.2 * max(w, h); principal point at the centre."""
    f = exif_focal_px(path) if path is not None else None
    if f is not None and f > 0:
        return Intrinsics(f, f, width / 2.0, height / 2.0, source="exif")
    f = PRIOR_FOCAL_FACTOR * max(width, height)
    return Intrinsics(f, f, width / 2.0, height / 2.0, source="prior 1.2*max(w,h)")


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temp file in the same folder, fsync, rename)."""
    import os
    import tempfile

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def save_mask(path: Path | str, mask: np.ndarray) -> None:
    """Write a bool mask as an 8-bit PNG (255 = object), atomically."""
    import cv2

    ok, buf = cv2.imencode(".png", (np.asarray(mask) > 0).astype(np.uint8) * 255)
    if not ok:
        raise OSError(f"could not encode mask {path}")
    atomic_write_bytes(Path(path), buf.tobytes())


def load_mask(path: Path | str) -> np.ndarray:
    import cv2

    m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if m is None:
        raise ImageError(f"cannot read mask {path}")
    return m > 127


# ---------------------------------------------------------------------------------------------------
# Point clouds (PLY, through open3d)
# ---------------------------------------------------------------------------------------------------
class Open3DUnavailable(ImportError):
    """open3d cannot be loaded here; the message is one line and says how to fix it."""


def import_open3d():
    """open3d, imported on first use (it is heavy); :class:`Open3DUnavailable` with a one-line, actionable
    message when it cannot be loaded (typically the system library libusb-1.0 is missing)."""
    try:
        import open3d as o3d  # noqa: PLC0415
    except OSError as e:  # e.g. "libusb-1.0.so.0: cannot open shared object file"
        if "libusb" in str(e):
            raise Open3DUnavailable(
                "open3d needs the system library libusb-1.0: install it "
                "(Debian/Ubuntu: sudo apt-get install libusb-1.0-0)"
            ) from None
        raise Open3DUnavailable(f"open3d cannot be loaded: {str(e).splitlines()[0]}") from None
    except ImportError as e:
        raise Open3DUnavailable(f"open3d is not installed ({e}); pip install open3d") from None
    return o3d


def write_ply(path: Path | str, xyz: np.ndarray, rgb: np.ndarray | None = None) -> None:
    """Write a point cloud as a binary little-endian PLY: ``x y z`` float (float32), and ``red green blue``
    uchar when ``rgb`` (N, 3) uint8 is given.  Written by open3d to a temp file in the same folder, then
    renamed over ``path`` (a reader never sees a half-written file).  Raises :class:`Open3DUnavailable` when
    open3d cannot be loaded, OSError when the file cannot be written."""
    import os
    import uuid

    path = Path(path)
    xyz = np.ascontiguousarray(np.asarray(xyz, dtype=np.float32).reshape(-1, 3))
    cols = None if rgb is None else np.ascontiguousarray(np.asarray(rgb, dtype=np.uint8).reshape(-1, 3))
    if cols is not None and len(cols) != len(xyz):
        raise ValueError(f"write_ply {path}: {len(xyz)} points but {len(cols)} colours")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:12]}.tmp.ply")  # open3d picks the format by suffix
    try:
        if len(xyz) == 0:  # open3d refuses to write an empty cloud: the header alone is the same file
            props = ["x", "y", "z"] if cols is None else ["x", "y", "z", "red", "green", "blue"]
            header = [
                "ply",
                "format binary_little_endian 1.0",
                "element vertex 0",
                *(f"property {'float' if p in 'xyz' else 'uchar'} {p}" for p in props),
                "end_header",
                "",
            ]
            tmp.write_bytes("\n".join(header).encode("ascii"))
        else:
            o3d = import_open3d()
            pc = o3d.t.geometry.PointCloud(o3d.core.Tensor(xyz))
            if cols is not None:
                pc.point.colors = o3d.core.Tensor(cols)
            if not o3d.t.io.write_point_cloud(str(tmp), pc, write_ascii=False) or not tmp.is_file():
                raise OSError(f"open3d could not write {path}")
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def read_ply(path: Path | str) -> tuple[np.ndarray, np.ndarray | None]:
    """Read a PLY point cloud with open3d: ``(xyz (N, 3) float64, rgb (N, 3) uint8 or None without colours)``.
    Raises FileNotFoundError for a missing file, ValueError for a file open3d cannot read as a point cloud."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such PLY file: {path}")
    o3d = import_open3d()
    pc = o3d.t.io.read_point_cloud(str(path))
    if "positions" not in pc.point:
        raise ValueError(f"{path}: not a PLY point cloud that open3d can read")
    xyz = pc.point.positions.numpy().astype(np.float64).reshape(-1, 3)
    if "colors" not in pc.point:
        return xyz, None
    cols = pc.point.colors.numpy()
    if cols.dtype != np.uint8:  # float colours in [0, 1]
        cols = np.clip(np.round(cols.astype(np.float64) * 255.0), 0, 255).astype(np.uint8)
    return xyz, cols.reshape(-1, 3)
